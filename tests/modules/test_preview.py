"""The Stage 1 TensorBoard preview is a callback the module adds itself; its grid is RGB | M* | R in viridis."""

import numpy as np
import torch
from matplotlib import colormaps

from gaft.data.preprocess import IMAGENET_MEAN, IMAGENET_STD
from gaft.modules.preview import RolloutPreview, colormap, preview_grid


class _Model(torch.nn.Module):
    """``rollout`` returns a known map: the row index scaled to [0, 1]."""

    device = torch.device("cpu")

    def rollout(self, images, out_size):
        h, w = out_size
        rows = torch.linspace(0, 1, h)[:, None].expand(h, w)
        return images[:, 0, 0, :1], rows.expand(images.shape[0], h, w)


class _Experiment:
    def __init__(self):
        self.images = []

    def add_image(self, tag, grid, global_step):
        self.images.append((tag, tuple(grid.shape), global_step))


def test_colormap_is_matplotlibs_viridis():
    maps = torch.tensor([[[0.0, 0.5, 1.0]]])  # [1, 1, 3]
    got = colormap(maps)[0, :, 0].T.numpy()  # [3 values, RGB]
    want = colormaps["viridis"](np.array([0, 128, 255]) / 255)[:, :3]
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_grid_rows_are_rgb_prior_rollout():
    rgb = torch.rand(2, 3, 6, 6)
    images = (rgb - torch.as_tensor(IMAGENET_MEAN)[:, None, None]) / torch.as_tensor(IMAGENET_STD)[:, None, None]
    batch = {"image": images, "prior": torch.zeros(2, 6, 6)}
    grid = preview_grid(_Model(), batch)
    assert grid.shape == (3, 12, 18)
    torch.testing.assert_close(grid[:, :6, :6], rgb[0], atol=1e-5, rtol=0)  # un-normalised RGB of frame 0
    torch.testing.assert_close(grid[:, 6:, 6:12], colormap(torch.zeros(1, 6, 6))[0])  # M* = 0 of frame 1
    assert torch.equal(grid[:, 5, 12:], colormap(torch.ones(1, 1, 6))[0, :, 0])  # R's last row is 1


def test_callback_logs_every_n_steps_from_the_datamodules_frames():
    class Trainer:
        is_global_zero, global_step = True, 0
        logger = type("Logger", (), {"experiment": _Experiment()})()
        datamodule = type("DM", (), {"preview_batch": lambda self, n: {"image": torch.zeros(n, 3, 4, 4),
                                                                        "prior": torch.zeros(n, 4, 4)}})()

    trainer, model, preview = Trainer(), _Model(), RolloutPreview(every_n_steps=2, frames=3)
    preview.on_train_start(trainer, model)
    for step in (1, 2, 3, 4):
        trainer.global_step = step
        preview.on_train_batch_end(trainer, model, None, None, step)
    assert [(s, shape) for _, shape, s in trainer.logger.experiment.images] == [(0, (3, 12, 12)), (2, (3, 12, 12)),
                                                                                (4, (3, 12, 12))]


def test_the_module_adds_the_preview_only_when_asked():
    import warnings

    from gaft.adapters import LoRAQKV
    from gaft.backbone import BackboneConfig, RandomInitWarning
    from gaft.modules.stage1 import GeoAnchoredAdaptation

    def module(every):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomInitWarning)
            return GeoAnchoredAdaptation(BackboneConfig(name="tiny", img_size=28), LoRAQKV(r=2), beta_kl=0.05,
                                         lr=1e-3, weight_decay=0.0, warmup_frac=0.0, preview_every_n_steps=every,
                                         preview_frames=3)

    assert module(0).configure_callbacks() == []
    (callback,) = module(5).configure_callbacks()
    assert isinstance(callback, RolloutPreview) and (callback.every_n_steps, callback.frames) == (5, 3)
