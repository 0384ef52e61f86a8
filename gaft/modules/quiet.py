"""Lightning's advertising tips ("💡 Tip: For seamless cloud ...") kept out of gaft's output.

Lightning logs them at INFO through one logger, once per Trainer; they name services gaft does not use and
would sit between a user's own progress lines. A logging filter drops exactly those records (every other
Lightning message still shows); it is installed when :mod:`gaft.modules` is imported, before any Trainer.
"""

from __future__ import annotations

import logging

LOGGER = "lightning.pytorch.utilities.rank_zero"
PREFIX = "💡 Tip:"


class DropTips(logging.Filter):
    """Refuses the records whose message starts with Lightning's tip prefix."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(PREFIX)


def silence_lightning_tips() -> None:
    """Install :class:`DropTips` on Lightning's rank-zero logger (idempotent)."""
    logger = logging.getLogger(LOGGER)
    if not any(isinstance(f, DropTips) for f in logger.filters):
        logger.addFilter(DropTips())
