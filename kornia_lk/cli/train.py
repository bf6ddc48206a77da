"""``kornia-lk train [fit|validate] [--config FILE.yaml] [--trainer.* / --model.* / --data.* ...]``: fine-tune a
feature pyramid for alignment with Lightning.

The command is :class:`lightning.pytorch.cli.LightningCLI` over :class:`~kornia_lk.training.AlignmentModule` and
:class:`~kornia_lk.training.AlignmentDataModule`, so every option Lightning users know works: ``--config``,
``--print_config``, ``--trainer.max_time``, ``--model.lr``, ``--data.batch_size``, ``--ckpt_path`` ... Without a
subcommand it runs ``fit``. What this command adds to a plain LightningCLI:

- outputs under ``--trainer.default_root_dir`` (default ``out/train``): ``metrics.csv`` (a CSV logger; TensorBoard
  logs in ``tensorboard/`` where ``tensorboard`` is installed), ``config.yaml`` and ``checkpoints/best.ckpt`` (the
  highest ``val/success``) and ``checkpoints/last.ckpt``; a ``validate`` run, or a resumed ``fit``, logs into
  ``validate/`` (``fit-2/``, ...) beside them, so that no run deletes another's metrics;
- a ``fit`` into a folder that already holds ``checkpoints/best.ckpt`` is refused before any work, unless it
  resumes (``--ckpt_path``);
- a bad option or configuration value is one ``kornia-lk: error: ...`` line and exit status 2.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import warnings
from pathlib import Path
from typing import Any

from kornia_lk.cli.common import PROG, CliError, add_command

__all__ = ["DEFAULT_ROOT", "SUBCOMMANDS", "add_parser", "main", "run"]

#: Lightning's subcommands that ``kornia-lk train`` offers; the first is the default.
SUBCOMMANDS = ("fit", "validate")

#: Where runs go without ``--trainer.default_root_dir``.
DEFAULT_ROOT = "out/train"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``train`` for ``kornia-lk --help``; its arguments are parsed by LightningCLI (:func:`main`)."""
    parser = add_command(
        subparsers,
        "train",
        help="fine-tune a feature pyramid for alignment (Lightning; kornia-lk train --help for its options)",
        add_help=False,
    )
    parser.add_argument("arguments", nargs=argparse.REMAINDER)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    return main(list(args.arguments))


def main(arguments: list[str]) -> int:
    """Run LightningCLI on ``arguments`` (``fit`` is prepended when no subcommand is given)."""
    if not arguments or (arguments[0] not in SUBCOMMANDS and arguments[0] not in ("-h", "--help")):
        arguments = [SUBCOMMANDS[0], *arguments]
    from argparse import ArgumentError

    # Lightning 2.6 calls jsonargparse APIs that jsonargparse 4.49 deprecates: warnings a user can do nothing about.
    os.environ.setdefault("JSONARGPARSE_DEPRECATION_WARNINGS", "off")
    try:
        with warnings.catch_warnings():  # the arguments are passed on purpose, not read from sys.argv
            warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
            _cli_class()(arguments)
    except ArgumentError as error:
        raise CliError(" ".join(str(error).split())) from None
    except SystemExit as done:  # --help, --print_config
        return done.code if isinstance(done.code, int) else 0
    return 0


def _cli_class() -> Any:
    """The LightningCLI subclass (built on first use: importing Lightning costs a second)."""
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.cli import LightningCLI
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from kornia_lk.training import AlignmentDataModule, AlignmentModule

    class TrainCLI(LightningCLI):
        """LightningCLI with the outputs, refusals and errors described in :mod:`kornia_lk.cli.train`."""

        def __init__(self, arguments: list[str]) -> None:
            strict = {"exit_on_error": False}
            super().__init__(
                AlignmentModule,
                AlignmentDataModule,
                args=arguments,
                trainer_defaults={"default_root_dir": DEFAULT_ROOT},
                save_config_kwargs={"overwrite": True},
                parser_kwargs={**strict, **{name: dict(strict) for name in SUBCOMMANDS}},
            )

        @staticmethod
        def subcommands() -> dict[str, set[str]]:
            return {name: LightningCLI.subcommands()[name] for name in SUBCOMMANDS}

        def before_instantiate_classes(self) -> None:
            config = self.config[self.subcommand]
            root = Path(config.trainer.default_root_dir or DEFAULT_ROOT)
            best = root / "checkpoints" / "best.ckpt"
            if self.subcommand == "fit" and best.exists() and not config.get("ckpt_path"):
                raise CliError(
                    f"{root} already holds a run ({best}): pass another --trainer.default_root_dir, or resume it "
                    f"with --ckpt_path {root / 'checkpoints' / 'last.ckpt'}"
                )

        def instantiate_trainer(self, **kwargs: Any) -> Any:
            config = self._get(self.config_init, "trainer", default={})
            root = str(config.get("default_root_dir") or DEFAULT_ROOT)
            if config.get("logger") is None:
                version = _log_version(Path(root), self.subcommand)
                loggers: list[Any] = [CSVLogger(root, name="", version=version)]
                try:
                    loggers.append(TensorBoardLogger(root, name="", version=str(Path(version) / "tensorboard")))
                except ModuleNotFoundError:  # tensorboard is optional
                    pass
                kwargs["logger"] = loggers
            validates = bool(self.datamodule.has_validation) if self.datamodule is not None else False
            self.trainer_defaults["callbacks"] = [
                ModelCheckpoint(
                    dirpath=str(Path(root) / "checkpoints"),
                    filename="best",
                    monitor="val/success" if validates else None,
                    mode="max",
                    save_last=True,
                    auto_insert_metric_name=False,
                    enable_version_counter=False,
                )
            ]
            return super().instantiate_trainer(**kwargs)

        def after_fit(self) -> None:
            callback = self.trainer.checkpoint_callback
            if self.trainer.is_global_zero and callback is not None and callback.best_model_path:
                print(f"{PROG} train: best checkpoint {callback.best_model_path}", file=sys.stderr)

    return TrainCLI


def _log_version(root: Path, subcommand: str) -> str:
    """The logs' folder under ``root``: ``root`` itself for a first ``fit``, else ``{subcommand}``,
    ``{subcommand}-2``, ... the first that does not exist, so that no run deletes another's ``metrics.csv``."""
    if subcommand == "fit" and not (root / "metrics.csv").exists():
        return ""
    names = (subcommand if count == 1 else f"{subcommand}-{count}" for count in itertools.count(1))
    return next(name for name in names if not (root / name).exists())
