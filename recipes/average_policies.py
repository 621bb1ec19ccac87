"""Average the network weights of snapshots of one training run into one policy (stochastic weight
averaging, post hoc), for evaluation like any snapshot.

    python recipes/average_policies.py --policies=pretrained/sapien_128px/scaled_cql/snapshots/step_1000.pt,\\
pretrained/sapien_128px/scaled_cql/snapshots/step_1500.pt,pretrained/sapien_128px/scaled_cql/snapshots/step_2000.pt \\
        --out=pretrained/sapien_128px/scaled_cql/averaged_1000_2000.pt
    python recipes/evaluate.py --checkpoint=pretrained/sapien_128px/scaled_cql/averaged_1000_2000.pt ...

The policies must come from one run (the same method, grid, resolution, dataset and seed); the new
file records which ones it averages. An existing ``--out`` is refused, never replaced.
"""

from __future__ import annotations

from pathlib import Path

from foldrl.agent.checkpoints import save_checkpoint
from foldrl.agent.training import average_policies
from foldrl.cli import run_recipe
from foldrl.config import ConfigError, parse_config
from foldrl.settings import AverageConfig


def main(argv=None) -> int:
    def body():
        cfg = parse_config(AverageConfig(), argv, prog="recipes/average_policies.py")
        if not cfg.out:
            raise ConfigError("--out=FILE is required")
        out = Path(cfg.out)
        if out.exists():
            raise FileExistsError(f"--out={out} exists; choose a new file (an existing policy is never replaced)")
        state = average_policies(list(cfg.policies))
        out.parent.mkdir(parents=True, exist_ok=True)
        save_checkpoint(state, out)
        steps = ", ".join(str(a["step"]) for a in state["meta"]["averaged"])
        print(f"{out}: the mean of {len(cfg.policies)} policies (steps {steps}) of {state['meta']['method']} "
              f"at {state['meta']['resolution']} px")

    return run_recipe(body)


if __name__ == "__main__":
    raise SystemExit(main())
