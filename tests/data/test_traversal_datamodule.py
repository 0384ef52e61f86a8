import numpy as np
import pytest
import torch
from stage1_fixtures import make_traversal

from gaft.data.forent_datamodule import ForEntDataModule, GlobalBatchSampler, split_by_sequence
from gaft.data.frame_prior import compute_prior
from gaft.data.rgbd import DatasetError
from gaft.priors import Proximity


@pytest.fixture(scope="module")
def traversal(tmp_path_factory):
    return make_traversal(tmp_path_factory.mktemp("trav"), frames=8, sequences=4, failed=(2,))


def test_split_holds_out_whole_sequences_reproducibly():
    sequences = [f"s{i % 40}" for i in range(400)]
    ids = [f"f{i}" for i in range(400)]
    train, val = split_by_sequence(sequences, ids, 0.05, seed=0)
    held = {sequences[i] for i in val}
    assert len(held) == 2  # round(0.05 * 40)
    assert held.isdisjoint({sequences[i] for i in train})  # no sequence on both sides
    assert len(train) + len(val) == 400 and len(val) == 20
    again = split_by_sequence(sequences, ids, 0.05, seed=0)[1]
    assert np.array_equal(val, again)
    others = {frozenset(sequences[i] for i in split_by_sequence(sequences, ids, 0.05, seed=s)[1]) for s in range(6)}
    assert len(others) > 1  # the seed chooses


def test_split_frames_without_sequence_are_their_own_group_and_one_sequence_fails():
    train, val = split_by_sequence([""] * 20, [f"f{i}" for i in range(20)], 0.1, seed=0)
    assert len(val) == 2 and len(train) == 18
    with pytest.raises(DatasetError, match="at least 2 sequences"):
        split_by_sequence(["a"] * 5, list("abcde"), 0.05, seed=0)
    assert len(split_by_sequence(["a"] * 5, list("abcde"), 0.0, seed=0)[1]) == 0


def test_global_batches_are_split_across_ranks_and_resume_mid_epoch():
    one = list(GlobalBatchSampler(21, 4, num_replicas=1, rank=0, seed=3))
    assert len(one) == 20  # 5 full batches, the incomplete last one dropped
    ranks = [list(GlobalBatchSampler(21, 2, num_replicas=2, rank=r, seed=3)) for r in range(2)]
    for b in range(5):  # global batch b of two ranks = batch b of one process with twice the batch size
        assert sorted(ranks[0][2 * b : 2 * b + 2] + ranks[1][2 * b : 2 * b + 2]) == sorted(one[4 * b : 4 * b + 4])
    sampler = GlobalBatchSampler(21, 4, seed=3)
    sampler.set_epoch(1)
    epoch1 = list(sampler)
    assert epoch1 != one  # a new order every epoch
    sampler.resume(1, batches_done=3)
    assert list(sampler) == epoch1[12:]
    assert list(sampler) == epoch1  # the skip applies once
    sampler.resume(0, batches_done=3)
    sampler.set_epoch(1)  # the skip belongs to epoch 0 only
    assert list(sampler) == epoch1


def test_items_and_failed_frames(traversal):
    dm = ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.25, split_seed=0)
    dm.setup()
    assert len(dm.train_set) + len(dm.val_set) == 8 and len(dm.val_set) == 2
    assert {dm.traversal.sequences[i] for i in dm.val_set.indices}.isdisjoint(
        dm.traversal.sequences[i] for i in dm.train_set.indices)
    everything = dm.train_set.indices + dm.val_set.indices
    items = {dm.traversal.frame_ids[i]: item for i, item in zip(everything, [*map(dm.train_set.__getitem__,
             range(len(dm.train_set))), *map(dm.val_set.__getitem__, range(len(dm.val_set)))])}
    bad = items["f002"]
    assert not bad["ok"] and bad["reason"] == "no_valid_depth" and bad["valid"].sum() == 0
    good = items["f000"]
    frame = dm.traversal.frame(0)
    pre, result = compute_prior(Proximity(), frame.rgb, frame.depth, frame.camera, "f000")
    assert good["ok"] and good["image"].shape == (3, 224, 224) and good["prior"].shape == (224, 224)
    assert torch.equal(good["prior"], torch.from_numpy(result.prior))
    # ImageNet normalisation of the preprocessed RGB
    red = pre.rgb[..., 0].astype(np.float32) / 255
    assert torch.allclose(good["image"][0], torch.from_numpy((red - 0.485) / 0.229), atol=1e-5)
    batch = dm.preview_batch(2)
    assert batch["image"].shape == (2, 3, 224, 224) and len(batch["frame_id"]) == 2


def test_prior_cache_is_used_and_a_stale_one_refused(traversal, tmp_path):
    from gaft.cli import main

    cache = tmp_path / "cache"
    assert main(["prior", "--data", str(traversal), "--out", str(cache)]) == 0
    online = ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.25, split_seed=0)
    cached = ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.25, split_seed=0,
                              prior_cache=str(cache))
    online.setup()
    cached.setup()
    for i in range(len(online.train_set)):
        a, b = online.train_set[i], cached.train_set[i]
        assert torch.equal(a["prior"], b["prior"]) and torch.equal(a["image"], b["image"]) and a["ok"] == b["ok"]
    stale = ForEntDataModule(str(traversal), Proximity(lam=0.5), batch_size=2, val_frac=0.25, split_seed=0,
                             prior_cache=str(cache))
    with pytest.raises(DatasetError, match=r"prior\.lam: 0\.3 in the cache, 0\.5 in the config.*stale"):
        stale.setup()
    other_size = ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.25, split_seed=0,
                                  prior_cache=str(cache), crop=224)
    with pytest.raises(DatasetError, match=r"preprocess\.crop: 448 in the cache, 224 in the config"):
        other_size.setup()
    (cache / "prior.json").unlink()
    with pytest.raises(DatasetError, match="no prior.json"):
        ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.25, split_seed=0,
                         prior_cache=str(cache)).setup()
