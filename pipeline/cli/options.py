"""Options and checks shared by the subcommands: option groups, validation, exit codes."""

from __future__ import annotations

import argparse
import math
import os

EXIT_ASSETS_FAILED = 3


class UsageError(ValueError):
    """A command-line option is out of range; exit 2 naming it, before any work starts."""


class OptionValueError(Exception):
    """A numeric option's value out of its range, raised while the command line is parsed, before any
    work; ``main`` prints it and exits 2. Not a ValueError: argparse would turn that into its own
    message without the rule."""


class Number:
    """The ``type=`` of a numeric option: an integer (``whole``) or a finite float within its bounds,
    or (``listed``) a comma-separated list of them (empty: none). ``min``/``max`` are inclusive,
    ``above``/``below`` exclusive; ``test`` is a further check that ``rule`` describes.
    :func:`name_numeric_options` binds each to its option, so a bad value is refused naming it."""

    def __init__(self, whole: bool, *, min=None, max=None, above=None, below=None, test=None,
                 rule: str | None = None, listed: bool = False, option: str = "", prog: str = "lato"):
        self.whole, self.min, self.max, self.above, self.below, self.test = whole, min, max, above, below, test
        self.listed, self.option, self.prog = listed, option, prog
        self.rule = rule or self._rule()

    def _rule(self) -> str:
        low = f">= {self.min}" if self.min is not None else f"> {self.above}" if self.above is not None else ""
        high = f"<= {self.max}" if self.max is not None else f"< {self.below}" if self.below is not None else ""
        if low and high:
            bounds = (f"in {'[' if self.min is not None else '('}{self.min if self.min is not None else self.above}, "
                      f"{self.max if self.max is not None else self.below}{']' if self.max is not None else ')'}")
        else:
            bounds = low or high
        what = "whole numbers" if self.whole and self.listed else "finite numbers" if self.listed else (
            "an integer" if self.whole else "a finite number")
        rule = f"{what} {bounds}".strip()
        return f"a comma-separated list of {rule}" if self.listed else rule

    def named(self, option: str, prog: str) -> "Number":
        return Number(self.whole, min=self.min, max=self.max, above=self.above, below=self.below, test=self.test,
                      rule=self.rule, listed=self.listed, option=option, prog=prog)

    def __call__(self, text: str):
        if self.listed:
            return [self._value(x, text) for x in text.split(",") if x.strip()]
        return self._value(text, text)

    def _value(self, item: str, text: str):
        try:
            v = float(item) if not self.whole or self.listed else int(item)
        except ValueError:
            v = None
        ok = v is not None and (isinstance(v, int) or math.isfinite(v) and not (self.whole and v != int(v)))
        ok = ok and (self.min is None or v >= self.min) and (self.max is None or v <= self.max)
        ok = ok and (self.above is None or v > self.above) and (self.below is None or v < self.below)
        if not (ok and (self.test is None or self.test(v))):
            raise OptionValueError(f"{self.prog}: error: {self.option or 'a numeric option'} must be {self.rule} "
                                   f"(got {text!r})")
        return v


def whole(min: int | None = None, max: int | None = None, rule: str | None = None, test=None) -> Number:
    """An integer option in [min, max]."""
    return Number(True, min=min, max=max, rule=rule, test=test)


def real(min: float | None = None, max: float | None = None, *, above: float | None = None,
         below: float | None = None, rule: str | None = None) -> Number:
    """A finite float option within the bounds (``above``/``below``: exclusive)."""
    return Number(False, min=min, max=max, above=above, below=below, rule=rule)


def number_list(min: float | None = None, max: float | None = None, *, above: float | None = None,
                whole: bool = False, rule: str | None = None) -> Number:
    """A comma-separated list of finite numbers within the bounds (``whole``: each a whole number),
    parsed to floats (``parse_values``)."""
    return Number(whole, min=min, max=max, above=above, rule=rule, listed=True)


positive_int = whole(1)
non_negative_int = whole(0)
seed = whole(0, (1 << 63) - 1, rule="an integer in [0, 2**63)")
signed_seed = whole(-(1 << 63), (1 << 63) - 1, rule="a 64-bit signed integer")
power_of_two = whole(1, test=lambda v: v & (v - 1) == 0, rule="a power of two")
positive_real = real(above=0)
fraction = real(0, 1)


def name_numeric_options(parser: argparse.ArgumentParser) -> None:
    """Bind every :class:`Number` ``type=`` of ``parser`` and its subcommands to its option and command,
    so that a bad value is refused as ``lato CMD: error: --opt must be RULE (got 'VALUE')``."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                name_numeric_options(sub)
        elif isinstance(action.type, Number):
            action.type = action.type.named(action.option_strings[-1] if action.option_strings else action.metavar,
                                             parser.prog)


def check(ok: bool, option: str, rule: str, value) -> None:
    if not ok:
        raise UsageError(f"{option} must be {rule} (got {value!r})")


def validate_options(args) -> None:
    """What no option's type checks alone (each value's range is checked while the command line is
    parsed, see :class:`Number`): the finest grid of ``lato shards``, --resolution * 2**levels <= 65536."""
    if getattr(args, "points", None) is None:
        return
    check(args.resolution << args.levels <= 1 << 16, "--levels", ">= 0 with resolution * 2**levels <= 65536",
          args.levels)


def normalize_config(args):
    from pipeline.run.normalize import NormalizeConfig

    return NormalizeConfig(min_faces=args.min_faces, max_faces=args.max_faces, max_components=args.max_components,
                           max_bytes=args.max_bytes, timeout_s=args.timeout, max_memory_gb=args.max_memory_gb,
                           isolate=not args.no_isolate, storage_options=storage_options(args))


def add_storage_options(p: argparse.ArgumentParser) -> None:
    """``--storage-option KEY=VALUE`` (repeatable) and ``--storage-options FILE.json``: fsspec's
    options for a dataset (and inputs) given as a URL (``s3://bucket/prefix``)."""
    g = p.add_argument_group("object storage (a DIR or --out given as an fsspec URL: s3://bucket/prefix, gs://...)")
    g.add_argument("--storage-option", action="append", default=None, metavar="KEY=VALUE",
                   help="an fsspec storage option (repeatable); VALUE is read as JSON when it parses, e.g. "
                        "anon=true or 'client_kwargs={\"endpoint_url\": \"http://HOST:9000\"}'. Credentials "
                        "are better left to the environment (AWS_ACCESS_KEY_ID, ...) or --storage-options: "
                        "a command line can be seen by other users; lato masks secrets wherever it shows or "
                        "keeps the command")
    g.add_argument("--storage-options", metavar="FILE.json", default=None,
                   help="a JSON object of fsspec storage options (the --storage-option values win)")


def storage_options(args) -> dict | None:
    """The fsspec storage options of ``--storage-options FILE`` and ``--storage-option KEY=VALUE``
    (the later wins), None when neither is given; UsageError naming the option when one is malformed."""
    import json

    options = {}
    path = getattr(args, "storage_options", None)
    if path:
        try:
            with open(path, encoding="utf-8") as fh:
                options = json.load(fh)
        except OSError as err:
            raise UsageError(f"--storage-options {path!r} cannot be read ({err.strerror or err})") from None
        except ValueError as err:
            raise UsageError(f"--storage-options {path!r} is not JSON ({err})") from None
        if not isinstance(options, dict):
            raise UsageError(f"--storage-options {path!r} must hold a JSON object of fsspec options")
    for item in getattr(args, "storage_option", None) or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():  # the value is not echoed: it may be a secret
            raise UsageError("--storage-option must be KEY=VALUE (got a value without a KEY= part)")
        try:
            options[key.strip()] = json.loads(value)
        except ValueError:
            options[key.strip()] = value
    return options or None


def curation_config(args):
    from pipeline.run.curate import CurationConfig

    licences = tuple(x for x in args.licenses.split(",") if x.strip()) if args.licenses is not None else None
    return CurationConfig(licenses=licences, near_duplicates=not args.no_near_duplicates,
                          min_face_recall=getattr(args, "min_face_recall", None),
                          min_face_precision=getattr(args, "min_face_precision", None),
                          max_collision_rate=getattr(args, "max_collision_rate", None))


def parse_values(text: str | list | None, option: str) -> list[float]:
    """The finite numbers of a comma-separated option (a list ``number_list`` parsed passes through)."""
    if isinstance(text, list):
        return text
    try:
        values = [float(x) for x in text.split(",") if x.strip()] if text else []
    except ValueError:
        values = [math.nan]
    if not all(math.isfinite(v) for v in values):
        raise UsageError(f"{option} must be a comma-separated list of finite numbers (got {text!r})")
    return values


def exit_code(n_failed: int, max_failed: int) -> int:
    return EXIT_ASSETS_FAILED if max_failed >= 0 and n_failed > max_failed else 0


def check_inputs_exist(inputs: list[str]) -> None:
    """Refuse a missing input before a cluster is started for nothing."""
    from pipeline.io.archive import is_member_path
    from pipeline.io.inputs import InputError

    missing = [i for i in inputs if not os.path.exists(i) and not is_member_path(i)]
    if missing:
        raise InputError(f"input {missing[0]!r} does not exist (expected a mesh file, a folder, a manifest "
                         "or ARCHIVE/member)")


def add_normalize_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("curation filters and per-asset guards")
    g.add_argument("--min-faces", type=non_negative_int, default=1,
                   help="filter assets with fewer faces after cleaning (default 1)")
    g.add_argument("--max-faces", type=positive_int, default=2_000_000,
                   help="filter assets with more faces after cleaning (default 2,000,000)")
    g.add_argument("--max-components", type=positive_int, default=None,
                   help="filter assets with more connected components (default: no limit)")
    g.add_argument("--max-bytes", type=positive_int, default=512 << 20,
                   help="fail files larger than this without reading them (default 512 MiB)")
    g.add_argument("--timeout", type=real(above=0, rule="a finite number of seconds > 0"), default=300.0,
                   help="per-asset time limit in seconds (default 300)")
    g.add_argument("--max-memory-gb", type=positive_real, default=8.0, help="per-asset memory limit in GiB (default 8)")
    g.add_argument("--no-isolate", action="store_true",
                   help="run assets in this process (no time/memory guard; for debugging)")
    add_curation_options(p)
    p.add_argument("--max-failed", type=whole(-1, rule=">= -1 (-1: never fail the run)"), default=0,
                   help=f"exit {EXIT_ASSETS_FAILED} when more than this many assets fail (default 0; -1: never)")


def add_curation_options(p: argparse.ArgumentParser) -> None:
    from pipeline.io.objaverse import INPUT_FORMATS

    g = p.add_argument_group("inputs, licences and near-duplicates")
    g.add_argument("--input-format", choices=INPUT_FORMATS, default=None,
                   help="read INPUT as an Objaverse 1.0 root (glbs/, object-paths.json, metadata/) or an Objaverse-XL "
                        "metadata Parquet with local paths (default: detected)")
    g.add_argument("--licenses", metavar="LIST", default=None,
                   help="keep only these licences, comma-separated (e.g. cc-by-4.0,cc0-1.0); "
                        "others end 'filtered: licence'")
    g.add_argument("--no-near-duplicates", action="store_true",
                   help="do not mark near-duplicates (same shape re-exported); exact duplicates are still marked")


def add_fidelity_filters(p: argparse.ArgumentParser) -> None:
    from pipeline.eval.fidelity import FIDELITY_RULES

    g = p.add_argument_group("fidelity filters (labels-only figures of the sample stage, in assets.parquet)")
    for rule in FIDELITY_RULES:
        g.add_argument(rule.option, type=fraction, default=None,
                       help=f"filter assets whose {rule.figure} is {'lower' if rule.sense == 'min' else 'higher'}")
    g.add_argument("--dry-run-filters", action="store_true",
                   help="compute nothing: print what these thresholds would remove from the run already in --out")


def add_face_rule_option(p: argparse.ArgumentParser) -> None:
    from pipeline.geometry.faces import DEFAULT_FACE_RULE, FACE_RULES

    p.add_argument("--face-rule", choices=FACE_RULES, default=DEFAULT_FACE_RULE,
                   help=f"faces from the edge graph: every 3-cycle ('cycles', the paper's) or 3-cycles minus K4 caps "
                        f"('caps'; default {DEFAULT_FACE_RULE})")


def add_run_options(p: argparse.ArgumentParser, default_workers: int | None, run_folder: bool = True) -> None:
    g = p.add_argument_group("execution")
    wdefault = "one per core (a Dask LocalCluster)" if default_workers is None else "0: in this process"
    g.add_argument("--workers", type=whole(0, rule=">= 0 (0 runs in this process)"), default=default_workers,
                   help=f"Dask worker processes on a LocalCluster; 0 runs in this process (default: {wdefault})")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                   help="run on an existing cluster started with `dask scheduler` / `dask worker` "
                        "(--out on a filesystem every worker sees, or on object storage: s3://...)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    if not run_folder:  # a stage without a resumable run folder (lato lod)
        return
    g.add_argument("--retry-failed", action="store_true", help="process assets that failed in an earlier run again")
    g.add_argument("--shard-bytes", type=positive_int, default=256 << 20,
                   help="target bytes per output file (default 256 MiB)")
    g.add_argument("--force", action="store_true",
                   help="use --out even when it holds files a lato run did not write (never deleted) "
                        "or the output of another stage")


def set_threads(args) -> None:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
