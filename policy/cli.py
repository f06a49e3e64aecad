"""Registers the policy commands (train, eval, study) with the `bindgen` CLI.

Each command lives in its own module and is imported only when run, so `bindgen generate` does not
import torch.
"""

from bindgen.cli import register


def _train(words: list[str]) -> int:
    from policy.train import cmd_train

    return cmd_train(words)


def _eval(words: list[str]) -> int:
    from policy.evaluate import cmd_eval

    return cmd_eval(words)


def _study(words: list[str]) -> int:
    from policy.study import cmd_study

    return cmd_study(words)


register("train", _train)
register("eval", _eval)
register("study", _study)
