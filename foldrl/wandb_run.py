"""Starting a wandb run that cannot hang the work it logs.

``wandb.init`` waits for its background service; on a busy machine (parallel sweep runs) it has
been seen to wait for many minutes. :func:`start_run` bounds that wait (wandb's own
``init_timeout``, ``FOLDRL_WANDB_TIMEOUT`` seconds, default 60) and, when it runs out or wandb
fails otherwise, warns once and continues with a disabled run: the work goes on, its files
(``losses.csv``, results) are written as always, only the wandb record is missing.
"""

from __future__ import annotations

import os
import sys

__all__ = ["start_run", "init_timeout"]

_MODES = ("offline", "online", "disabled", "shared", "dryrun", "run")


def init_timeout() -> float:
    raw = os.environ.get("FOLDRL_WANDB_TIMEOUT", "60")
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"FOLDRL_WANDB_TIMEOUT must be a number of seconds, got {raw!r}") from None
    if not value > 0:
        raise ValueError(f"FOLDRL_WANDB_TIMEOUT must be > 0 seconds, got {raw!r}")
    return value


def start_run(**init_kwargs):
    """``wandb.init(**init_kwargs)`` in offline mode unless ``WANDB_MODE`` says otherwise, bounded in
    time; a disabled run (same interface, logs nothing) if it cannot start."""
    import wandb

    timeout = init_timeout()
    mode = os.environ.get("WANDB_MODE", "offline")
    if mode not in _MODES:
        raise ValueError(f"WANDB_MODE must be one of {', '.join(_MODES)}, got {mode!r}")
    init_kwargs.setdefault("mode", mode)
    init_kwargs.setdefault("reinit", "finish_previous")
    try:
        return wandb.init(settings=wandb.Settings(init_timeout=timeout), **init_kwargs)
    except Exception as err:  # wandb's timeout (CommError), a broken service, a bad WANDB_MODE
        reason = (str(err).strip().splitlines() or ["-"])[0]
        print(f"warning: wandb did not start within {timeout:g} s ({type(err).__name__}: {reason}); "
              "continuing with wandb logging off", file=sys.stderr)
        kwargs = {k: v for k, v in init_kwargs.items() if k in ("project", "config", "dir")}
        return wandb.init(mode="disabled", reinit="finish_previous", **kwargs)
