"""Lightning's advertising tips stay out of gaft's output; Lightning's other messages do not."""

from __future__ import annotations

import logging

import lightning as L
import torch

from gaft.modules.quiet import LOGGER, DropTips, silence_lightning_tips


class _Tiny(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)

    def training_step(self, batch, index):
        return self.layer(batch).sum()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _fit_messages(tmp_path, caplog) -> list[str]:
    caplog.clear()
    trainer = L.Trainer(max_epochs=1, default_root_dir=tmp_path, enable_progress_bar=False, enable_model_summary=False)
    with caplog.at_level(logging.INFO, logger=LOGGER):
        trainer.fit(_Tiny(), torch.utils.data.DataLoader(torch.randn(4, 2), batch_size=2))
    return [r.getMessage() for r in caplog.records]


def test_tips_are_dropped_and_other_messages_kept(tmp_path, caplog):
    logger = logging.getLogger(LOGGER)
    kept = [f for f in logger.filters if isinstance(f, DropTips)]
    for f in kept:  # without the filter, Lightning prints its tips: the test sees what it removes
        logger.removeFilter(f)
    try:
        assert any(m.startswith("💡 Tip") for m in _fit_messages(tmp_path / "a", caplog))
    finally:
        silence_lightning_tips()
        silence_lightning_tips()  # idempotent
    assert sum(isinstance(f, DropTips) for f in logger.filters) == 1
    messages = _fit_messages(tmp_path / "b", caplog)
    assert not any("Tip" in m for m in messages)
    assert any("GPU available" in m for m in messages)  # Lightning's own information still shows
