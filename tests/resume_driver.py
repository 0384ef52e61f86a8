"""A Stage 1 fit in its own process, for the resume tests: ``python resume_driver.py ROOT OUT EPOCHS [KILL] [CKPT]``,
or ``python resume_driver.py --serve``: a fork server that pays the imports once and runs each fit read from
stdin (a JSON list ``[ROOT, OUT, EPOCHS, KILL, CKPT]`` per line) in a child forked for it, answering each line
with the child's exit status (``-9`` for SIGKILL) on stdout.

``KILL`` is ``step:N`` (SIGKILL at the start of the Nth training batch, after the checkpoint of step N-1),
``epoch:N`` (SIGKILL at the start of epoch N) or ``saved:N`` (SIGKILL just after ``last.ckpt`` of step N is
written, before anything else runs: the window between a checkpoint and what follows it); a checkpoint is
written after every step, and ``last.ckpt`` is what a resume reads. At the end the process writes
``OUT/result.pt``: global step and adapter state.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import warnings

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback

from gaft.adapters import LoRAQKVMLP
from gaft.backbone import BackboneConfig
from gaft.data.forent_datamodule import ForEntDataModule
from gaft.modules import AdapterCheckpoint, GeoAnchoredAdaptation
from gaft.priors import Proximity


class Kill(Callback):
    def __init__(self, what: str, at: int) -> None:
        self.what, self.at = what, at

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if self.what == "step" and trainer.global_step == self.at:
            os.kill(os.getpid(), signal.SIGKILL)

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        if self.what == "epoch" and trainer.current_epoch == self.at:
            os.kill(os.getpid(), signal.SIGKILL)


def _kill_after_saving(step: int) -> None:
    save = AdapterCheckpoint._save_checkpoint

    def save_then_kill(self, trainer, filepath: str) -> None:
        save(self, trainer, filepath)
        if os.path.basename(filepath) == "last.ckpt" and trainer.global_step == step:
            os.kill(os.getpid(), signal.SIGKILL)

    AdapterCheckpoint._save_checkpoint = save_then_kill


def main(root: str, out: str, epochs: int, kill: str | None, ckpt: str | None) -> None:
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    pl.seed_everything(0, verbose=False)
    module = GeoAnchoredAdaptation(BackboneConfig(name="tiny"), LoRAQKVMLP(r=4), beta_kl=0.05, lr=5e-3,
                                   weight_decay=0.01, warmup_frac=0.2)
    data = ForEntDataModule(root, Proximity(), batch_size=2, val_frac=0.2, split_seed=0, shuffle_seed=0)
    callbacks: list[Callback] = [AdapterCheckpoint(dirpath=out, save_last=True, every_n_train_steps=1,
                                                   filename="step{step}", save_top_k=-1)]
    if kill:
        what, at = kill.split(":")
        callbacks.append(Kill(what, int(at)))
        if what == "saved":
            _kill_after_saving(int(at))
    trainer = pl.Trainer(accelerator="cpu", max_epochs=epochs, logger=False, enable_progress_bar=False,
                         enable_model_summary=False, num_sanity_val_steps=0, callbacks=callbacks,
                         default_root_dir=out)
    trainer.fit(module, data, ckpt_path=ckpt)
    torch.save({"global_step": trainer.global_step, "adapter": module.adapter.state_dict()}, f"{out}/result.pt")


def serve() -> None:
    """One forked child per line of stdin; nothing has run in this process that a child could inherit (no
    OpenMP pool, no seeded generator), so each fit starts as a fresh interpreter's would."""
    for line in sys.stdin:
        root, out, epochs, kill, ckpt = json.loads(line)
        pid = os.fork()
        if pid == 0:  # the child: its stdout is the protocol's, so it writes to stderr
            os.dup2(2, 1)
            code = 0
            try:
                main(root, out, int(epochs), kill or None, ckpt or None)
            except BaseException:  # noqa: BLE001 - reported, and the exit status says so
                import traceback

                traceback.print_exc()
                code = 1
            finally:
                sys.stderr.flush()
                os._exit(code)
        _, status = os.waitpid(pid, 0)
        print(os.waitstatus_to_exitcode(status), flush=True)


if __name__ == "__main__":
    if sys.argv[1:] == ["--serve"]:
        serve()
    else:
        args = sys.argv[1:] + [None] * (5 - len(sys.argv[1:]))
        main(args[0], args[1], int(args[2]), args[3] or None, args[4] or None)
