import time

import pytest
from helpers import UnstartableFactory

from foldrl.env_workers import env_pool


def test_a_pool_whose_workers_cannot_start_fails_instead_of_restarting_them():
    start = time.perf_counter()
    with pytest.raises(RuntimeError, match=r"the 2 worker process\(es\) did not start within 20 s"):
        with env_pool(2, UnstartableFactory(), start_timeout=20):
            pytest.fail("the pool's body ran")
    assert time.perf_counter() - start < 60
