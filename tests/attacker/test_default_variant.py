"""The bounded (projected) BIM is the default of every place that runs an attack (issue 10).

Each default is read from where a user meets it: the attacker node's parameters, training's
config, evaluation's config and CLI. A change of one of them alone fails here.
"""

from __future__ import annotations

import argparse

from attacker_node.bim import DEFAULT_VARIANT, AttackConfig
from attacker_node.runner import AttackerConfig
from trainer.cli import add_attack_arguments
from trainer.learning.config import TrainConfig
from trainer.reporting.evaluate import EvalConfig


def test_projected_is_the_default_everywhere():
    assert DEFAULT_VARIANT == "projected"
    parser = argparse.ArgumentParser()
    add_attack_arguments(parser)
    assert parser.parse_args([]).variant == "projected"
    assert AttackConfig().variant == "projected"
    assert AttackerConfig().variant == "projected"
    assert TrainConfig().attack_variant == "projected"
    assert EvalConfig().variant == "projected"
