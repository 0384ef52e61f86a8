"""A backbone made by ``gaft pretrain`` is named for what it is in reports: a stand-in for DINOv2."""

from __future__ import annotations

import json
from pathlib import Path

from gaft.evaluation.paper import display_name, short_name
from gaft.evaluation.provenance import Backbone, pretrained_by_gaft


def _card(folder, objective: str, synthetic: bool) -> str:
    corpus = folder / "corpus"
    (corpus / "traversal").mkdir(parents=True)
    if synthetic:
        (corpus / "synth.json").write_text("{}")  # what gaft synth leaves at a corpus's root
    (folder / "backbone.safetensors").write_bytes(b"")
    (folder / "backbone.card.json").write_text(json.dumps({
        "format": "gaft-pretrained-backbone", "objective": objective,
        "corpus": {"root": str(corpus / "traversal")}}))
    return str(folder / "backbone.safetensors")


def test_the_card_says_what_the_stand_in_was_trained_on(tmp_path):
    assert pretrained_by_gaft(_card(tmp_path / "a", "geometry", synthetic=True)) == "synthetic depth"
    assert pretrained_by_gaft(_card(tmp_path / "b", "geometry", synthetic=False)) == "depth"
    assert pretrained_by_gaft(_card(tmp_path / "c", "geometry+distill", synthetic=True)) == (
        "synthetic depth and a DINOv2 teacher")
    assert pretrained_by_gaft(str(tmp_path / "no_card.pth")) is None
    assert pretrained_by_gaft(None) is None


def test_reports_name_the_stand_in_plainly():
    stand_in = Backbone("compact_xs14", random_init=False, pretrained_by_gaft="synthetic depth")
    assert display_name("frozen_rollout", stand_in.text) == (
        "Frozen compact_xs14 ViT pretrained by gaft on synthetic depth, a stand-in for DINOv2")
    assert Backbone("tiny", random_init=True).text == "tiny ViT, random init"  # unchanged for the others
    assert Backbone("dinov2_vits14", random_init=False).text == "DINOv2"


def test_an_entry_and_its_frozen_control_are_named_from_the_stage1_config(tmp_path, monkeypatch):
    import yaml

    from gaft.evaluation.evaluations import RunInfo
    from gaft.evaluation.provenance import backbones

    monkeypatch.chdir(tmp_path)  # the fit's config names the weights relative to where it ran
    weights = _card(tmp_path / "pretrain", "geometry", synthetic=True)
    run = tmp_path / "gaft" / "stage1"
    (run / "checkpoints").mkdir(parents=True)
    relative = str(Path(weights).relative_to(tmp_path))
    (run / "config.yaml").write_text(yaml.safe_dump(
        {"model": {"init_args": {"backbone": {"name": "compact_xs14", "weights": relative}}}}))
    adapter = run / "checkpoints" / "best.adapter.safetensors"
    record = {"backbone": {"name": "compact_xs14", "weights": "backbone.safetensors", "weights_sha256": "ab"}}
    (run / "checkpoints" / "best.adapter.json").write_text(json.dumps(record))
    adapter.write_bytes(b"")
    summary = {"backbone": {"name": "compact_xs14", "weights_sha256": "ab"}}
    gaft = RunInfo(tmp_path, {**summary, "adapter_file": str(adapter)}, "gaft_qkv", 0, None, None, "table1")
    frozen = RunInfo(tmp_path, summary, "frozen_rollout", -1, None, None, "table1")
    monkeypatch.setattr("gaft.evaluation.provenance.adapter_record", lambda info: record if info is gaft else None)
    named = backbones([gaft, frozen])
    assert named["frozen_rollout"].pretrained_by_gaft == "synthetic depth"  # through the same weights' hash
    assert "a stand-in for DINOv2" in named["gaft_qkv"].text


def test_figure_2_names_a_frozen_backbone_by_having_no_runs_not_by_its_entry_name():
    text = "tiny ViT, random init"
    assert short_name("frozen_rollout", text, runless=True) == "Frozen (tiny ViT, random init)"
    assert short_name("my_frozen_baseline", text, runless=True) == "my_frozen_baseline (tiny ViT, random init)"
    assert short_name("frozen_but_trained", text, runless=False) == "frozen_but_trained"  # it has runs
    assert short_name("frozen_rollout", "DINOv2", runless=True) == "Frozen"  # DINOv2 needs no words
