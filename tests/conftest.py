import os

import numpy as np
import pytest

os.environ.setdefault("WANDB_MODE", "disabled")

from envs import make_env  # noqa: E402

RES = 64  # tests run the analytic env at 64 px; the paper's 200 px is the recipes' default


@pytest.fixture
def env():
    e = make_env("ideal", resolution=RES, seed=0)
    yield e
    e.close()


def value(img: np.ndarray) -> np.ndarray:
    return img.max(axis=-1).astype(np.float32) / 255.0
