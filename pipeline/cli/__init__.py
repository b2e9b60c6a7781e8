"""The ``lato`` command line: one subcommand per stage, each with --help.

The subcommands live in rooms by group: :mod:`pipeline.cli.data` (normalize, shards, lod, verify),
:mod:`pipeline.cli.inspect` (show, format, oracle, filters, report, attribution) and
:mod:`pipeline.cli.model` (train-vae, train-flow, reconstruct, generate, remesh); shared option groups
and checks are in :mod:`pipeline.cli.options`; what each subcommand writes, checked and locked by
:func:`main` before its handler runs, is in :mod:`pipeline.cli.outputs`. Each handler imports what
it needs when it runs, so ``lato --help`` loads neither the preprocessing stack nor torch.
"""

from __future__ import annotations

import argparse
import errno
import signal
import sys
import threading

from pipeline.cli import data, inspect, model
from pipeline.cli.options import EXIT_ASSETS_FAILED, OptionValueError, UsageError, name_numeric_options
from pipeline.run.executors import request_stop, stop_requested

__all__ = ["EXIT_ASSETS_FAILED", "UsageError", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lato", description="LATO-style mesh dataset pipeline.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    data.add_commands(sub)
    inspect.add_commands(sub)
    model.add_commands(sub)
    name_numeric_options(parser)
    return parser


def printable(text: str) -> str:
    """``text`` safe for a terminal: control characters other than newline and tab as escapes
    (no escape sequence from an asset's uid or path reaches the terminal), and what UTF-8 cannot
    encode (a file name that is not UTF-8) as backslash escapes."""
    text = "".join(c if c.isprintable() or c in "\n\t" else repr(c)[1:-1] for c in text)
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand: its outputs checked (``pipeline.cli.outputs``), the folder it writes locked
    while the handler runs; a usage error, an unusable output or a held lock exits 2 with the message."""
    from pipeline.cli.outputs import check_outputs, output_lock
    from pipeline.format.outputs import OutDirError
    from pipeline.io.inputs import InputError

    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    try:
        args = build_parser().parse_args(argv)
    except OptionValueError as err:  # a numeric option out of range: refused while parsing, before any work
        print(err, file=sys.stderr)
        return 2
    previous = _exit_on_sigterm()
    try:
        check_outputs(args)
        with output_lock(args, argv):
            status = args.func(args)
        return stop_requested() or status
    except (InputError, OutDirError, FileNotFoundError, KeyError, ValueError) as err:
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"lato {args.command}: error: {printable(str(msg))}", file=sys.stderr)
        return 2
    except Exception as err:  # noqa: BLE001 - a filesystem or a store that refused: one line; anything else raises
        what = storage_failure(err) if isinstance(err, OSError) else None
        what = what or store_failure(err) or _corrupt_again(err)
        if what is None:
            raise
        print(f"lato {args.command}: error: {printable(what)}", file=sys.stderr)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _corrupt_again(err: BaseException) -> str | None:
    """A committed piece corrupt again after the run redid it (``runner.run``): the disk or store fails."""
    from pipeline.run.workdir import CorruptPiece

    if isinstance(err, CorruptPiece):
        return f"{err}, again after its work was redone: the disk or the store is failing (check it, then run again)"
    return None


# what the filesystem refused: a full disk or quota, a permission, a read-only filesystem
_STORAGE_ERRNOS = {errno.ENOSPC: "no space left on the device", errno.EDQUOT: "disk quota exceeded",
                   errno.EACCES: "permission denied", errno.EPERM: "operation not permitted",
                   errno.EROFS: "read-only filesystem"}


def storage_failure(err: BaseException) -> str | None:
    """The one-line message of a write the filesystem refused (``err`` an OSError, or the error a
    library raised from one), None for any other error. The commands write every file under a
    temporary name and rename it into place, so nothing half-written is left under a final name, and
    the same command resumes once the cause is fixed."""
    code = getattr(err, "errno", None)
    if code not in _STORAGE_ERRNOS:
        text = str(err)
        code = next((c for c in _STORAGE_ERRNOS if f"[Errno {c}]" in text or f"errno {c}]" in text), None)
    if code is None:
        return None
    where = getattr(err, "filename", None)
    fix = "free some space" if code in (errno.ENOSPC, errno.EDQUOT) else "give a folder it may write"
    return (f"{_STORAGE_ERRNOS[code]}{f' writing {where}' if where else ''}; nothing half-written is left under a "
            f"final name: {fix} and run the same command again")


# the packages whose errors mean a store (or the network to it) failed, not our code
_STORE_PACKAGES = ("botocore", "aiobotocore", "s3fs", "aiohttp", "gcsfs", "google", "adlfs", "azure", "fsspec")


def store_failure(err: BaseException) -> str | None:
    """The one-line message of an object store that cannot be reached or refused a request (an
    endpoint that does not answer within its deadline, credentials refused, a bucket that is not
    there), None for any other error."""
    chain, e = [], err
    while e is not None and len(chain) < 5:
        chain.append(e)
        e = e.__cause__ or e.__context__
    found = next((e for e in chain if type(e).__module__.split(".")[0] in _STORE_PACKAGES), None)
    if found is None and isinstance(err, (TypeError, ValueError)) and _raised_in_store(err):
        # an option the store's library does not take, or takes as another type (a misspelt key)
        return (f"a storage option is not one the store takes: {type(err).__name__}: "
                f"{' '.join(str(err).split())[:240]}; check --storage-option / --storage-options (fsspec's "
                "options of the URL's filesystem)")
    if found is None:
        return None
    detail = " ".join(str(found).split())[:240] or "no detail"
    return (f"the store failed: {type(found).__name__}: {detail}; nothing half-written is left under a final name: "
            "run the same command again once the store answers (a run resumes)")


def _raised_in_store(err: BaseException) -> bool:
    """Whether the innermost frame of ``err``'s traceback is in a store's library."""
    tb = err.__traceback__
    module = None
    while tb is not None:
        module = tb.tb_frame.f_globals.get("__name__", "")
        tb = tb.tb_next
    return bool(module) and module.split(".")[0] in _STORE_PACKAGES


def _exit_on_sigterm():
    """Make SIGTERM (``kill``, a batch system's time limit) unwind like Ctrl-C does: ``finally`` blocks
    run, so the folder's lock is released and guarded children are stopped; the exit status is 143.
    Returns the handler it replaced (None off the main thread, where no handler can be set)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def terminate(signum, frame):
        request_stop(128 + signum)  # also seen by the task loops, should the exception below be swallowed
        raise SystemExit(128 + signum)

    return signal.signal(signal.SIGTERM, terminate)
