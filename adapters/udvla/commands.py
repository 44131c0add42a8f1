"""UD-VLA's `vla-bench` commands: `train udvla` and `ablate` (registered in ``vla_bench.registry``).

Training and the ablations live with the model they train: the harness core only records datasets and
evaluates policies, and imports no model code. Parsers are built without importing torch; the work is
imported when a command runs.
"""
from __future__ import annotations

from vla_bench.registry import Command


def _train_arguments(p) -> None:
    p.add_argument("model", choices=["udvla"])
    p.add_argument("--data", required=True, help="a LeRobot v3.0 dataset (vla-bench record)")
    p.add_argument("--out", required=True, help="checkpoint folder (--policy-arg checkpoint=OUT)")
    p.add_argument("--config", help="YAML file of TrainConfig fields")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    p.add_argument("--no-progress", action="store_true")


def _train(args) -> int:
    from vla_bench.adapters.udvla.train_udvla import cmd_train

    return cmd_train(args)


def _ablate_arguments(p) -> None:
    from vla_bench.adapters.udvla.ablate import add_arguments

    add_arguments(p)


def _ablate(args) -> int:
    from vla_bench.adapters.udvla.ablate import cmd_ablate

    return cmd_ablate(args)


TRAIN = Command(help="train a policy from a recorded dataset (resumes from OUT)", add_arguments=_train_arguments,
                run=_train)
ABLATE = Command(help="the UD-VLA paper's ablations at small scale: train variants from one dataset, evaluate "
                      "each on the same episodes, one table per ablation",
                 add_arguments=_ablate_arguments, run=_ablate)
