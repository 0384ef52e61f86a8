"""A ``--backbone`` option of a jsonargparse parser, as the commands declare it, for the backbone tests."""

from __future__ import annotations

from gaft.backbone import BackboneConfig


def parse_backbone(argv: list[str]) -> BackboneConfig:
    """The :class:`BackboneConfig` that ``argv`` gives a parser with one ``--backbone`` option (a bad value exits,
    as a command's parser does)."""
    from jsonargparse import ArgumentParser

    parser = ArgumentParser()
    parser.add_argument("--backbone", type=BackboneConfig, default=BackboneConfig())
    args = parser.parse_args(argv)
    instantiate = getattr(parser, "instantiate", None) or parser.instantiate_classes  # renamed in 4.49
    return instantiate(args).backbone
