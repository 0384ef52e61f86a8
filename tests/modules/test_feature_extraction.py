import warnings

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from hazard_fixtures import make_hazard_set

from gaft.backbone import BackboneConfig, RandomInitWarning
from gaft.data.hazard_datamodule import HazardDataModule
from gaft.evaluation.cache import FeatureCache, cache_key
from gaft.evaluation.features import load_features
from gaft.evaluation.protocol import ProtocolConfig
from gaft.modules.extractor import HazardFeatureExtractor
from gaft.pipelines.hazard import cache_records, extract_features, hazard_evaluation

SIZE = 42  # 3×3 patches of 14 px: fast, and still a real rollout over 10 tokens


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def hazard_root(tmp_path_factory):
    return make_hazard_set(tmp_path_factory.mktemp("hz"), positives={"log": 3, "protrusion": 3}, normals=6)


def _extractor(tmp_path, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        return hazard_evaluation(
            backbone=BackboneConfig(name="tiny", img_size=SIZE),
            **{"method": "frozen_test", "out_dir": str(tmp_path / "out"), **kwargs}
        )


def _trainer():
    return pl.Trainer(
        accelerator="cpu", devices=1, logger=False, enable_progress_bar=False, enable_model_summary=False,
        enable_checkpointing=False,
    )


def _by_hand(model: HazardFeatureExtractor, images: torch.Tensor) -> dict[str, np.ndarray]:
    """docs/method.md §6 and §9 written out: full rollout product, CLS row, normalised weights, weighted token sum."""
    with torch.no_grad():
        out = model.backbone(images, return_attention=True)
        n = out.attentions[0].shape[-1]
        eye = torch.eye(n)
        rollout = eye.expand(images.shape[0], n, n)
        for attn in out.attentions:  # oldest first: the newest block ends up on the left
            tilde = 0.5 * attn + 0.5 * eye
            tilde = tilde / tilde.sum(-1, keepdim=True)
            rollout = tilde @ rollout
        a = rollout[:, 0, 1:]  # [B, P]
        w = a / a.sum(1, keepdim=True)
        return {
            "rollout": (w[:, :, None] * out.patches).sum(1).numpy(),
            "mean": out.patches.mean(1).numpy(),
            "cls": out.cls.numpy(),
        }


def test_predict_writes_features_equal_to_the_hand_computed_pooling(hazard_root, tmp_path):
    model = _extractor(tmp_path)
    dm = HazardDataModule(str(hazard_root), batch_size=7, variants=2, size=SIZE)
    extract_features(_trainer(), model, dm)
    tables = {p: load_features(tmp_path / "out" / f"features_{p}.npz") for p in ("rollout", "mean", "cls")}
    rows = [0, 4, 11, 12, 17, len(dm.rows) - 1]  # originals of both labels and variants, across batches
    images = torch.stack([dm.dataset[i]["image"] for i in rows])
    expected = _by_hand(model, images)
    for p, table in tables.items():
        assert table.features.shape == (12 + 6 * 2, 32)
        np.testing.assert_allclose(table.features[rows], expected[p], rtol=1e-4, atol=1e-5)
        assert table.meta["pooling"] == p and table.meta["method"] == "frozen_test"
        assert table.meta["adapter_params"] == 0
        assert table.frame_id.tolist() == dm.rows.frame_id.tolist()
    # the three poolings are different features of the same tokens
    assert not np.allclose(tables["rollout"].features, tables["mean"].features, atol=1e-3)
    assert not np.allclose(tables["rollout"].features, tables["cls"].features, atol=1e-3)
    # the variant rows hold features of augmented pixels, not copies of their source
    assert not np.allclose(tables["mean"].features[12], tables["mean"].features[0], atol=1e-4)
    assert not (tmp_path / "out" / "results.csv").exists()  # predict only writes features


def test_extract_skips_attention_without_rollout(tmp_path):
    model = _extractor(tmp_path, pooling=["mean", "cls"])
    calls = []
    original = model.backbone.forward

    def spy(x, return_attention=False):
        calls.append(return_attention)
        return original(x, return_attention)

    model.backbone.forward = spy
    feats = model.model(torch.randn(2, 3, SIZE, SIZE))  # the pure torch model
    assert calls == [False] and set(feats) == {"mean", "cls"} and feats["mean"].shape == (2, 32)


def test_cache_keys_separate_pooling_adapter_and_augmentation(hazard_root, tmp_path):
    model = _extractor(tmp_path)
    dm = HazardDataModule(str(hazard_root), variants=2, size=SIZE)
    dm.setup()
    keys = {p: k for p, (k, _) in cache_records(model, dm).items()}
    assert len(set(keys.values())) == 3
    other_seed = HazardDataModule(str(hazard_root), variants=2, augment_seed=1, size=SIZE)
    other_seed.setup()
    assert cache_records(model, other_seed)["rollout"][0] != keys["rollout"]
    record = cache_records(model, dm)["rollout"][1]
    assert record["adapter"] == "none" and record["backbone"]["img_size"] == SIZE and record["pooling"] == "rollout"
    assert cache_key(record) == keys["rollout"]
    other_backbone = _extractor(tmp_path, pooling="rollout")
    other_backbone.backbone_config.seed = 1  # another random init is another backbone
    assert cache_records(other_backbone, dm)["rollout"][0] != keys["rollout"]


def test_cache_entry_of_other_rows_is_a_miss(hazard_root, tmp_path):
    model = _extractor(tmp_path, cache_dir=str(tmp_path / "cache"))
    dm = HazardDataModule(str(hazard_root), variants=1, size=SIZE)
    extract_features(_trainer(), model, dm)
    cache = FeatureCache(tmp_path / "cache")
    key = cache_records(model, dm)["mean"][0]
    assert key in cache and cache.get(key, dm.rows.frame_id) is not None
    with pytest.warns(UserWarning, match="other rows"):
        assert cache.get(key, dm.rows.frame_id[::-1]) is None
    cache.path(key).write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="unreadable"):
        assert cache.get(key) is None


def test_bad_settings_are_refused(hazard_root, tmp_path):
    with pytest.raises(ValueError, match="distinct modes of rollout, mean, cls"):
        _extractor(tmp_path, pooling=["rollout", "max"])
    with pytest.raises(ValueError, match="--model.adapter"):
        _extractor(tmp_path, require_adapter=True)
    with pytest.raises(ValueError, match=r"uses \{run\}"):
        _extractor(tmp_path, out_dir="x/run{run}")
    with pytest.raises(ValueError, match="unknown protocol key"):
        ProtocolConfig.coerce({"repetition": 3})
    assert ProtocolConfig.coerce({"repetitions": 3, "probe": {"steps": 5}}).probe.steps == 5
    model = _extractor(tmp_path)
    dm = HazardDataModule(str(hazard_root), variants=0, size=56)
    with pytest.raises(ValueError, match="data.size 56 differs from model.backbone.img_size 42"):
        extract_features(_trainer(), model, dm)


def test_a_run_of_the_bare_extractor_names_the_entry_point(tmp_path):
    """The settings of a run are the runner's: the extractor class alone is refused with a user error."""
    from gaft.errors import UserError
    from gaft.pipelines.hazard import Stage2Runner

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        bare = HazardFeatureExtractor(backbone=BackboneConfig(name="tiny", img_size=SIZE))
    with pytest.raises(UserError, match="gaft.pipelines.hazard.hazard_evaluation"):
        Stage2Runner(bare, _trainer())
    runner = Stage2Runner(_extractor(tmp_path, pooling=["cls", "mean"], out_dir=str(tmp_path / "{method}_{pooling}")),
                          _trainer())
    assert runner.out_dir == tmp_path / "frozen_test_cls" and runner.cache_dir == f"{tmp_path}/frozen_test_cls/cache"
