"""How every recipe ends: its exit code and a one-line message instead of a traceback.

* bad settings or input (``ConfigError``, ``DatasetSettingsError``, a damaged dataset, a file that
  is not a checkpoint, a file where a folder belongs, a dataset or file that is not there, any other
  ``ValueError``, e.g. a goal that cannot be made): ``error: ...``, exit 2;
* the fold server gone or refusing (``ConnectionError``, the hardware backend): exit 3;
* Ctrl-C or SIGTERM: exit 130.

In the last two cases nothing collected is lost, and the message says what is kept and that
running the same command resumes.
"""

from __future__ import annotations

import os
import sys
from typing import Callable

from foldrl.interrupts import terminate_as_interrupt

__all__ = ["run_recipe"]


def run_recipe(body: Callable[[], object], kept: str = "the dataset, the last checkpoint and every finished evaluation trial are saved") -> int:
    """Run ``body`` (parse the settings, do the work, print the result); return the exit code (0, or
    the int ``body`` returns: the sweep's 1 when runs failed)."""
    terminate_as_interrupt()
    try:
        code = body()
    except (FileExistsError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError, ValueError) as err:
        # ConfigError, DatasetSettingsError, CheckpointError and DatasetDamagedError are ValueErrors
        print(f"error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of our output went away (``recipe --help | head``): end quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except ConnectionError as err:
        print(f"error: {err}\n{kept}; run the same command to resume", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"\ninterrupted: {kept}; run the same command to resume", file=sys.stderr)
        return 130
    return code if isinstance(code, int) else 0
