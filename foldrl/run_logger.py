"""The metrics logger of a training run or an experiment: TorchRL's loggers, chosen by name.

``logger="wandb"`` (the default; offline unless ``WANDB_MODE`` says otherwise), ``"csv"`` (files
under ``<out>/logs``), ``"tensorboard"`` (needs the ``tensorboard`` package) or ``""`` (none) pick
:func:`torchrl.record.loggers.get_logger`'s logger. Whatever the choice, training also writes
``losses.csv`` itself: that file is trimmed to the checkpoint on a resume, so it always equals the
uninterrupted run's, which TorchRL's loggers do not promise.

``wandb.init`` waits for its background service; on a busy machine (parallel sweep runs) that wait
has lasted many minutes. It is bounded here (wandb's ``init_timeout``: ``FOLDRL_WANDB_TIMEOUT``
seconds, default 60); when it runs out, or wandb fails otherwise, one warning is printed and the
run goes on with TorchRL's CSV logger in its place.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["LOGGERS", "check_logger", "make_logger", "init_timeout", "wandb_run"]

LOGGERS = ("wandb", "csv", "tensorboard", "")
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


def check_logger(kind: str) -> None:
    """Refuse an unknown logger name or a bad ``WANDB_MODE`` before any work starts."""
    if kind not in LOGGERS:
        raise ValueError(f"logger must be one of {', '.join(repr(k) for k in LOGGERS)}, got {kind!r}")
    if kind == "wandb":
        mode = os.environ.get("WANDB_MODE", "offline")
        if mode not in _MODES:
            raise ValueError(f"WANDB_MODE must be one of {', '.join(_MODES)}, got {mode!r}")
        init_timeout()
    if kind == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise ValueError("logger 'tensorboard' needs the tensorboard package (pip install tensorboard)") from None


def make_logger(kind: str, out: str | Path, name: str, project: str = "foldrl", config: dict | None = None):
    """A TorchRL logger writing under ``out`` (``None`` for ``kind=""``), its settings logged."""
    from torchrl.record.loggers import get_logger

    check_logger(kind)
    if not kind:
        return None
    log_dir = str(Path(out) / "logs")
    if kind == "wandb":
        import wandb

        timeout = init_timeout()
        try:
            logger = get_logger("wandb", str(out), name, wandb_kwargs={
                "project": project, "config": config or {}, "mode": os.environ.get("WANDB_MODE", "offline"),
                "reinit": "finish_previous", "settings": wandb.Settings(init_timeout=timeout), "log_env_packages": False})
            return logger
        except Exception as err:  # wandb's timeout (CommError), a broken service, no network or key
            reason = (str(err).strip().splitlines() or ["-"])[0]
            print(f"warning: wandb did not start within {timeout:g} s ({type(err).__name__}: {reason}); "
                  f"continuing with the csv logger under {log_dir}", file=sys.stderr)
            kind = "csv"
    logger = get_logger(kind, log_dir, name)
    if config:
        logger.log_hparams({k: str(v) for k, v in config.items()})
    return logger


def wandb_run(logger):
    """The wandb run behind ``logger``, or ``None`` for another logger (sweep settings live there)."""
    from torchrl.record.loggers.wandb import WandbLogger

    return logger.experiment if isinstance(logger, WandbLogger) else None
