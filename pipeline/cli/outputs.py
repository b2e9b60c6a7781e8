"""What each subcommand writes and reads, in one table (:data:`WRITES`): ``main`` checks every output
against the rules of ``pipeline.format.outputs`` before the handler runs, and holds the advisory lock
(``pipeline.format.lock``) of the folder a subcommand writes while it runs.

A subcommand that writes a folder or a file has its row here; ``tests/run/test_outputs.py`` fails
when a parser has an output option that is not in the table.
"""

from __future__ import annotations

import contextlib
import os
import shlex
from dataclasses import dataclass

__all__ = ["WRITES", "Writes", "check_outputs", "output_lock"]


@dataclass(frozen=True)
class Writes:
    """One output of a subcommand: the option naming it, whether it is a folder (of the kind
    ``pipeline.format.outputs.kind_of(command)``) or a file, and the options naming its inputs."""

    inputs: tuple[str, ...]   # argparse dests holding input paths (a string, a list, or None)
    folder: bool = True
    option: str = "--out"
    walked: bool = False      # folder inputs are searched for the mesh files the command writes
    unless: str | None = None  # an argparse dest that, when set, makes the command write nothing

    @property
    def dest(self) -> str:
        return self.option.lstrip("-").replace("-", "_")


def _file(inputs: tuple[str, ...], option: str = "--out") -> Writes:
    return Writes(inputs, folder=False, option=option)


WRITES: dict[str, tuple[Writes, ...]] = {
    "normalize": (Writes(("inputs",)),),
    "shards": (Writes(("inputs",), unless="dry_run_filters"),),
    "lod": (Writes(("inputs",), walked=True),),
    "encode": (Writes(("vae", "data")),),
    "train-vae": (Writes(("manifest", "init")),),
    "train-flow": (Writes(("manifest", "vae", "latents")),),
    "reconstruct": (Writes(("run", "manifest")),),
    "generate": (Writes(("vae", "structure", "latent")),),
    "report": (_file(("dir", "oracle")), _file(("dir", "oracle", "out"), "--screenshot")),
    "attribution": (_file(("dir",)),),
    "remesh": (_file(("input", "vae", "latent")),),
    "show": (_file(("dir",), "--npz"),),
    "oracle": (_file(("dir",), "--json"),),
}


def _writes(args) -> list[tuple[Writes, str]]:
    """The outputs this invocation writes, with their paths."""
    found = []
    for w in WRITES.get(args.command, ()):
        path = getattr(args, w.dest, None)
        if path is not None and not (w.unless and getattr(args, w.unless, None)):
            found.append((w, str(path)))
    return found


def _inputs(args, w: Writes) -> list[str]:
    out = []
    for dest in w.inputs:
        value = getattr(args, dest, None)
        out.extend(value if isinstance(value, list) else [] if value is None else [value])
    return [str(v) for v in out]


def check_outputs(args) -> None:
    """Raise OutDirError when an output of ``args.command`` breaks a rule (reads only)."""
    from pipeline.cli.options import storage_options
    from pipeline.format.outputs import check_output_file, check_output_folder, kind_of
    from pipeline.format.storage import is_remote, open_output

    label = f"`lato {args.command}`"
    for w, path in _writes(args):
        inputs = _inputs(args, w)
        if not w.folder:
            check_output_file(path, label, inputs=inputs, option=w.option)
        elif args.command in ("normalize", "shards"):
            from pipeline.format.storage import open_output
            from pipeline.run.outdir import check_out_dir

            check_out_dir(open_output(path, storage_options(args)), writes_shards=args.command == "shards",
                          force=args.force, inputs=inputs)
        else:
            check_output_folder(open_output(path, storage_options(args)) if is_remote(path) else path,
                                kind_of(args.command), label, inputs=inputs, force=getattr(args, "force", None),
                                resume=getattr(args, "resume", False), walked=w.walked)


def output_lock(args, argv: list[str]):
    """A context holding the lock of the folder ``args.command`` writes (none for a file output, and
    none on a ``torchrun`` rank other than 0: rank 0 holds it for the run). The command line kept in
    the lock has its secrets masked (``storage.mask_argv``)."""
    from pipeline.cli.options import storage_options
    from pipeline.format.lock import OutputLock
    from pipeline.format.storage import mask_argv

    folders = [path for w, path in _writes(args) if w.folder]
    if not folders or os.environ.get("RANK", "0") != "0":
        return contextlib.nullcontext()
    return OutputLock.acquire(folders[0], "lato " + shlex.join(mask_argv(argv)),
                              storage_options=storage_options(args))
