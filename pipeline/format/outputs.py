"""What each command writes, and the rules every command's output path obeys.

One table, :data:`KINDS`: per kind of output folder, the commands that write it, its signature files
(a folder holding any of them *is* that kind's output) and the names the commands write there.

=================  =======================  ===============================  ===========================
kind               commands                 signature files                  also writes
=================  =======================  ===============================  ===========================
dataset            normalize, shards        manifest.json, assets.parquet    run.json, meshes/, shards/,
                                                                             _work/
LOD set            lod                      lod.jsonl                        manifest.jsonl, meshes/,
                                                                             _work/
latent set         encode                   latents.json                     latents/, _work/
training run       train-vae, train-flow    checkpoint.pt, autoencoder.pt    config.json, log.csv, tb/
reconstruction     reconstruct              metrics.jsonl                    one mesh file per asset
generated set      generate                 generated.jsonl                  generated-NN.obj|glb
=================  =======================  ===============================  ===========================

The rules (:func:`check_output_folder`, :func:`check_output_file`; each breach raises
:class:`OutDirError`, which the ``lato`` command turns into exit 2 with its message):

- A folder output is never one of the command's own inputs, nor a folder that holds one (the output
  would overwrite or mix with it); for ``lato lod``, whose folder inputs are searched for mesh files,
  never a folder inside a folder input either (the next run would read its own variants).
- A folder output never holds another kind's output (``--force``, where a command has it, writes
  beside it; nothing of it is deleted). A training run that already holds a trained model is only
  continued (``--resume``).
- A file output (``lato report``, ``attribution``, ``remesh``, ``show --npz``, ``oracle --json``) is
  not a folder, not one of the command's inputs, and not one of the files of an output folder (a
  dataset's ``manifest.json``, a run's ``checkpoint.pt``, anything under a dataset's ``meshes/``).
- A command deletes only files of its own names (the dataset commands: see ``pipeline.run.outdir``).
- The advisory lock file :data:`LOCK_FILE` (``pipeline.format.lock``) belongs to every kind: no rule
  counts it as a file of unknown origin, and no manifest lists it.
- Only a dataset or a latent set may be written to object storage (an fsspec URL such as ``s3://bucket/prefix``,
  ``pipeline.format.storage``); any other output is a local path, and a URL there is refused.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from pipeline.format import layout
from pipeline.format.storage import Store, is_remote, mask_url, open_output

__all__ = ["KINDS", "LOCK_FILE", "OutDirError", "OutputKind", "check_output_file", "check_output_folder",
           "folder_kinds", "is_lock_name", "kind_of"]

LOCK_FILE = ".lato-lock"  # the advisory lock of a command writing the folder (pipeline.format.lock)
_LOCK_NAME = re.compile(re.escape(LOCK_FILE) + r"(\.tmp-[0-9a-f]{8}|\.takeover)?$")
_TMP = r"(\.tmp(-[0-9a-f]+)?)?"  # a temporary of the name: .tmp, .tmp-<pid> or .tmp-<8 hex digits>

# the dataset's own names, also used by pipeline.run.outdir to tell its files from anyone else's
DATASET_ROOT_NAMES = (layout.MANIFEST_FILE, layout.ASSETS_FILE, layout.RUN_INFO_FILE)
DATASET_DIRS = (layout.MESHES_DIR, layout.SHARDS_DIR, layout.WORK_DIR)
DATASET_ROOT_TMP = re.compile("(" + "|".join(re.escape(n) for n in DATASET_ROOT_NAMES) + ")" + layout.TMP_PATTERN
                              + "$")
DATASET_DATA = re.compile(layout.DATA_FILE_PATTERN + "$")
DATASET_DATA_TMP = re.compile(layout.DATA_FILE_PATTERN + layout.TMP_PATTERN + "$")


class OutDirError(ValueError):
    """An output path cannot be used as asked; the message names it, says what is there and what to do."""


@dataclass(frozen=True)
class OutputKind:
    """One kind of output folder: who writes it, how to recognise it, what is its own."""

    name: str
    commands: tuple[str, ...]
    signature: tuple[str, ...]  # a folder holding any of these files is this kind's output
    files: tuple[str, ...]      # regular expressions of the other files it writes (paths relative to the folder)
    folders: tuple[str, ...]    # sub-folders wholly its own

    @property
    def writers(self) -> str:
        return " / ".join(f"`lato {c}`" for c in self.commands)

    def owns(self, rel: str) -> bool:
        """Whether the relative path ``rel`` (``/``-separated) is one of this kind's own files."""
        if is_lock_name(rel) or rel.split("/", 1)[0] in self.folders:
            return True
        names = "|".join(re.escape(n) for n in self.signature)
        return any(re.fullmatch(f"({pattern}){_TMP}", rel) for pattern in (names, *self.files))


DATASET = OutputKind("dataset", ("normalize", "shards"), (layout.MANIFEST_FILE, layout.ASSETS_FILE),
                     (re.escape(layout.RUN_INFO_FILE),), DATASET_DIRS)
LOD_SET = OutputKind("LOD set", ("lod",), ("lod.jsonl",), (r"manifest\.jsonl",),
                     (layout.MESHES_DIR, layout.WORK_DIR))
TRAINING_RUN = OutputKind("training run", ("train-vae", "train-flow"), ("checkpoint.pt", "autoencoder.pt"),
                          (r"config\.json", r"log\.csv"), ("tb",))
LATENT_SET = OutputKind("latent set", ("encode",), ("latents.json",), (), ("latents", layout.WORK_DIR))
RECONSTRUCTION = OutputKind("reconstruction", ("reconstruct",), ("metrics.jsonl",), (r"[^/]+\.(obj|glb)",), ())
GENERATED = OutputKind("generated set", ("generate",), ("generated.jsonl",), (r"generated-\d+\.(obj|glb)",), ())
KINDS = (DATASET, LOD_SET, LATENT_SET, TRAINING_RUN, RECONSTRUCTION, GENERATED)


def is_lock_name(rel: str) -> bool:
    """The lock file, or a temporary of it (a run taking or taking over the lock)."""
    return _LOCK_NAME.match(rel) is not None


def kind_of(command: str) -> OutputKind:
    """The kind of folder ``command`` (a subcommand name) writes."""
    for kind in KINDS:
        if command in kind.commands:
            return kind
    raise KeyError(f"`lato {command}` writes no output folder")


def folder_kinds(folder: str | Store) -> list[tuple[OutputKind, list[str]]]:
    """The kinds whose output ``folder`` (a path, an fsspec URL or a Store) holds, each with the
    signature files found."""
    store = open_output(folder)
    found = []
    for kind in KINDS:
        marks = [n for n in kind.signature if _is_file(store, n)]
        if marks:
            found.append((kind, marks))
    return found


def _is_file(store: Store, rel: str) -> bool:
    """Whether ``rel`` is a file of ``store`` (locally: a file or a link to one)."""
    return os.path.isfile(store.join(rel)) if store.local else store.isfile(rel)


def _inside(path: str, folder: str) -> bool:
    """Whether ``path`` is ``folder`` or lies inside it (both resolved, links followed)."""
    path, folder = os.path.realpath(path), os.path.realpath(folder)
    return os.path.commonpath([path, folder]) == folder


def _existing(inputs) -> list[str]:
    """The inputs that name something on disk (a config name such as ``tiny`` is no path)."""
    return [str(i) for i in inputs if i is not None and os.path.exists(str(i))]


def check_output_folder(out: str | Store, kind: OutputKind, label: str, *, inputs=(), force: bool | None = None,
                        resume: bool = False, trained: str | None = None, walked: bool = False,
                        what: str | None = None) -> None:
    """Raise OutDirError when ``label`` (e.g. "`lato lod`") may not write the ``kind`` folder ``out``
    (a path; for a dataset also an fsspec URL or a Store).

    ``inputs``: the command's input paths; ``force``: the command's ``--force`` (None: it has none);
    ``resume``: its ``--resume`` (a training run); ``trained``: the file whose presence means a
    trained model is there (default: any signature file of ``kind``), ``what`` names that model;
    ``walked``: folder inputs are searched for files of the kind the command writes. Reads only."""
    if isinstance(out, Store) or is_remote(out):
        _check_store_folder(open_output(out), kind, label, inputs=inputs, force=force)
        return
    if os.path.exists(out) and not os.path.isdir(out):
        raise OutDirError(f"--out {out!r} exists and is not a folder: give --out a folder")
    for item in _existing(inputs):
        if _inside(item, out):
            raise OutDirError(f"--out {out!r} holds an input of {label} ({item!r}); the output would overwrite or "
                              "mix with it: give --out a folder of its own")
        if walked and os.path.isdir(item) and _inside(out, item):
            raise OutDirError(f"--out {out!r} lies inside the input folder {item!r}, so a later run would read "
                              f"what {label} writes there as inputs: give --out a folder outside it")
    if not os.path.isdir(out):
        return
    for other, marks in folder_kinds(out):
        if other is kind:
            continue
        if force:
            continue
        hint = ", or --force to write beside it (nothing of it is deleted)" if force is not None else ""
        raise OutDirError(f"--out {out!r} holds the output of {other.writers} (a {other.name}: {', '.join(marks)}); "
                          f"{label} would write into it: give --out a folder of its own{hint}")
    if kind is TRAINING_RUN and not resume:
        names = (trained,) if trained else kind.signature
        if any(os.path.exists(os.path.join(out, n)) for n in names):
            raise OutDirError(f"{out} already holds a trained {what or 'model'}: pass --resume to continue it, "
                              "or a new --out")


def _check_store_folder(store: Store, kind: OutputKind, label: str, *, inputs=(), force: bool | None) -> None:
    """``check_output_folder`` for a folder on a store (an fsspec URL): only a dataset goes there."""
    out = store.url
    if store.local:  # a Store of a local folder: the local rules
        check_output_folder(store.root, kind, label, inputs=inputs, force=force)
        return
    if kind not in (DATASET, LATENT_SET):
        raise OutDirError(f"--out {out!r}: {label} writes a local folder; only `lato normalize`, `lato shards` and "
                          "`lato encode` write to object storage (give a local path)")
    if store.isfile(""):
        raise OutDirError(f"--out {out!r} is an object, not a folder (prefix): give --out a folder")
    for item in inputs:
        item = mask_url(str(item))
        if item == out or item.startswith(out + "/"):
            raise OutDirError(f"--out {out!r} holds an input of {label} ({item!r}); the output would overwrite or "
                              "mix with it: give --out a folder of its own")
    for other, marks in folder_kinds(store):
        if other is not kind and not force:
            hint = ", or --force to write beside it (nothing of it is deleted)" if force is not None else ""
            raise OutDirError(f"--out {out!r} holds the output of {other.writers} (a {other.name}: "
                              f"{', '.join(marks)}); {label} would write into it: give --out a folder of its own{hint}")


def check_output_file(path: str, label: str, *, inputs=(), option: str = "--out") -> None:
    """Raise OutDirError when ``label`` may not write the file ``path`` (given as ``option``): a URL
    (files are written locally), a folder, one of the command's ``inputs``, or a file of an output
    folder (see :data:`KINDS`). Reads only."""
    if is_remote(path):
        raise OutDirError(f"{option} {mask_url(path)!r}: {label} writes a local file (give a local path; copy it "
                          "to object storage afterwards)")
    if os.path.isdir(path):
        raise OutDirError(f"{option} {path!r} is a folder: give the name of the file to write")
    for item in _existing(inputs):
        if os.path.realpath(item) == os.path.realpath(path):
            raise OutDirError(f"{option} {path!r} is an input of {label}; it would be overwritten: give another file")
    real = os.path.realpath(path)
    folder = os.path.dirname(real)
    for _ in range(3):  # the file's folder, and two above it (a dataset's meshes/..., a run's tb/...)
        rel = os.path.relpath(real, folder).replace(os.sep, "/")
        for kind, marks in folder_kinds(folder):
            if kind.owns(rel):
                raise OutDirError(f"{option} {path!r} is a file of the {kind.name} in {folder!r} (written by "
                                  f"{kind.writers}; it holds {', '.join(marks)}): {label} would replace it; write "
                                  "to a path that is none of that folder's own files")
        parent = os.path.dirname(folder)
        if parent == folder:
            break
        folder = parent
