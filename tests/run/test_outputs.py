"""Every command's output path obeys one set of rules (``pipeline.format.outputs``), and a folder being
written is locked (``pipeline.format.lock``): no command writes over its own input or into another
command's output, two runs never write one folder at once, a stale lock is taken over, and a lock
never outlives its command."""

import json
import os
import socket
import subprocess
import sys

import pytest

from conftest import REPO, SAMPLE_CORPUS
from pipeline.cli import build_parser, main
from pipeline.cli.outputs import WRITES, output_lock
from pipeline.format.lock import LOCK_FILE, LockError, OutputLock, lock_holder
from pipeline.format.outputs import KINDS, OutDirError, check_output_file, check_output_folder, kind_of

FOX = SAMPLE_CORPUS / "glb/bevy_Fox.glb"
FEW = [SAMPLE_CORPUS / p for p in ("glb/trimesh_nested.glb", "stl/trimesh_soup.stl")]


def shards(out, *extra, inputs=FEW):
    return main(["shards", *map(str, inputs), "--out", str(out), "--points", "5000", "--workers", "0", "--quiet",
                 "--max-failed", "-1", *extra])


def listing(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")) if folder.exists() else None


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "data"
    assert shards(out) == 0
    return out


# ----------------------------------------------------------------------------- a command's own input


def test_lod_never_replaces_its_input_manifest(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    manifest = data / "manifest.jsonl"
    rows = [{"path": str(FOX), "uid": "fox"}, {"path": str(tmp_path / "not-yet-downloaded.glb"), "uid": "later"}]
    manifest.write_text("".join(json.dumps(r) + "\n" for r in rows))
    before = manifest.read_bytes()
    assert main(["lod", str(manifest), "--out", str(data), "--ratios", "0.5", "--quiet", "--max-failed", "-1"]) == 2
    err = capsys.readouterr().err
    assert f"--out {str(data)!r} holds an input of `lato lod`" in err and "folder of its own" in err
    assert manifest.read_bytes() == before and listing(data) == ["manifest.jsonl"]


def test_lod_output_inside_a_folder_input_is_refused(tmp_path, capsys):
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "fox.glb").write_bytes(FOX.read_bytes())
    assert main(["lod", str(raw), "--out", str(raw / "lod"), "--ratios", "0.5", "--quiet"]) == 2
    assert "lies inside the input folder" in capsys.readouterr().err and listing(raw) == ["fox.glb"]


def test_a_run_folder_given_as_out_and_as_input_is_refused(tmp_path, capsys):
    run = tmp_path / "vae"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "checkpoint.pt").write_bytes(b"weights")
    args = ["train-flow", "latent", "--manifest", str(tmp_path), "--vae", str(run), "--out", str(run), "--resume"]
    assert main(args) == 2
    assert "holds an input of `lato train-flow`" in capsys.readouterr().err
    assert (run / "checkpoint.pt").read_bytes() == b"weights"


# ----------------------------------------------------------------------------- another command's output

SIGNATURES = {  # one folder of each kind, as its command leaves it
    "dataset": {"manifest.json": "{}", "assets.parquet": ""},
    "LOD set": {"lod.jsonl": "", "manifest.jsonl": ""},
    "latent set": {"latents.json": "{}"},
    "training run": {"config.json": "{}", "checkpoint.pt": ""},
    "reconstruction": {"metrics.jsonl": ""},
    "generated set": {"generated.jsonl": ""},
}


def _command(command, out, tmp_path):
    mesh, m, run = str(FOX), str(tmp_path / "m.json"), str(tmp_path / "run")
    return {"normalize": ["normalize", mesh, "--quiet"],
            "shards": ["shards", mesh, "--points", "5000", "--quiet"],
            "lod": ["lod", mesh, "--quiet"],
            "encode": ["encode", "--vae", run, "--data", m, "--quiet"],
            "train-vae": ["train-vae", "--manifest", m, "--config", "tiny", "--steps", "1", "--quiet"],
            "train-flow": ["train-flow", "structure", "--manifest", m, "--vae", "tiny", "--steps", "1", "--quiet"],
            "reconstruct": ["reconstruct", run, "--manifest", m, "--quiet"],
            "generate": ["generate", "--vae", run, "--structure", run, "--latent", run]}[command] + ["--out", str(out)]


CASES = [(command, other.name) for kind in KINDS for command in kind.commands for other in KINDS if other is not kind]


@pytest.mark.parametrize("command, other", CASES, ids=[f"{c}-into-{o.replace(' ', '-')}" for c, o in CASES])
def test_no_command_writes_into_another_commands_output(tmp_path, capsys, command, other):
    out = tmp_path / "out"
    out.mkdir()
    for name, text in SIGNATURES[other].items():
        (out / name).write_text(text)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(_command(command, out, tmp_path)) == 2
    err = capsys.readouterr().err
    assert f"--out {str(out)!r} holds the output of" in err and f"(a {other}:" in err and "folder of its own" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing written, no lock left


def test_every_kind_is_recognised_by_its_own_commands_output(tmp_path, dataset):
    """The signature table matches what the commands write (the file names they define)."""
    from lato_model.infer.generate import GENERATED_FILE
    from lato_model.infer.reconstruct import METRICS_FILE
    from lato_model.train.flow import AUTOENCODER
    from lato_model.train.trainer import CHECKPOINT_FILE
    from lato_model.train.vae import CONFIG_FILE
    from pipeline.format.latents import LATENTS_DIR, LATENTS_MANIFEST, PIECE_FILE

    assert set(kind_of("encode").signature) == {LATENTS_MANIFEST}
    assert kind_of("encode").owns(PIECE_FILE.format(3))
    assert kind_of("encode").owns(f"{LATENTS_DIR}/latents-00003.parquet")
    assert set(kind_of("reconstruct").signature) == {METRICS_FILE}
    assert set(kind_of("generate").signature) == {GENERATED_FILE}
    assert set(kind_of("train-vae").signature) == {CHECKPOINT_FILE, AUTOENCODER}
    assert kind_of("train-flow").owns(CONFIG_FILE) and kind_of("train-flow").owns("log.csv")
    lod = tmp_path / "lod"
    assert main(["lod", str(FOX), "--out", str(lod), "--ratios", "0.5", "--quiet"]) == 0
    for kind in KINDS:
        if kind.name == "LOD set":
            check_output_folder(str(lod), kind, "`lato lod`")  # its own output: accepted
        else:
            with pytest.raises(OutDirError, match="holds the output of `lato lod`"):
                check_output_folder(str(lod), kind, "test")
    assert all(kind_of("lod").owns(str(p.relative_to(lod))) for p in lod.rglob("*") if p.is_file())
    assert main(["lod", str(FOX), "--out", str(lod), "--ratios", "0.5", "--quiet"]) == 0  # its own: a rerun
    with pytest.raises(OutDirError, match="holds the output of `lato normalize` / `lato shards`"):
        check_output_folder(str(dataset), kind_of("reconstruct"), "test")
    assert all(kind_of("shards").owns(str(p.relative_to(dataset))) for p in dataset.rglob("*") if p.is_file())


# ----------------------------------------------------------------------------- file outputs


@pytest.mark.parametrize("name", ["manifest.json", "assets.parquet", "shards/shard-00000.parquet"])
def test_attribution_and_report_never_overwrite_a_datasets_own_files(dataset, capsys, name):
    before = (dataset / name).read_bytes()
    for command in (["attribution", str(dataset)], ["report", str(dataset), "--sample", "1", "--worst", "0"]):
        assert main([*command, "--out", str(dataset / name)]) == 2
        err = capsys.readouterr().err
        assert f"is a file of the dataset in {str(dataset)!r}" in err and "write to a path" in err
        assert (dataset / name).read_bytes() == before


def test_file_outputs_refuse_a_folder_and_an_input(tmp_path, dataset, capsys):
    assert main(["attribution", str(dataset), "--out", str(dataset)]) == 2
    assert "is a folder" in capsys.readouterr().err
    oracle = tmp_path / "oracle.jsonl"
    oracle.write_text("")
    assert main(["report", str(dataset), "--oracle", str(oracle), "--out", str(oracle)]) == 2
    assert "is an input of `lato report`" in capsys.readouterr().err and oracle.read_text() == ""
    mesh = tmp_path / "fox.glb"
    mesh.write_bytes(FOX.read_bytes())
    assert main(["remesh", str(mesh), "--vae", "x", "--latent", "x", "--vertices", "100", "--out", str(mesh)]) == 2
    assert "is an input of `lato remesh`" in capsys.readouterr().err
    check_output_file(str(dataset / "report.html"), "`lato report`", inputs=[str(dataset)])  # beside them: fine
    check_output_file(str(dataset / "attribution.md"), "`lato attribution`", inputs=[str(dataset)])


def test_every_output_option_of_every_subcommand_is_in_the_table():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    outputs = {"--out", "--npz", "--json", "--screenshot"}
    for command, p in sub.choices.items():
        options = {o for a in p._actions for o in a.option_strings} & outputs
        declared = {w.option for w in WRITES.get(command, ())}
        assert options == declared, f"`lato {command}` writes {sorted(options)}; the table says {sorted(declared)}"


# ----------------------------------------------------------------------------- the lock

HOLD = ("import sys; from pipeline.format.lock import OutputLock; lock = OutputLock.acquire(sys.argv[1], "
        "'lato shards first run'); print('held', flush=True); sys.stdin.read(); lock.release()")


def test_a_second_run_on_the_same_folder_is_refused_naming_the_first(tmp_path, capsys):
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], cwd=REPO, stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert first.stdout.readline().strip() == "held"
        assert shards(out) == 2
        err = capsys.readouterr().err
        assert f"{str(out)!r} is being written by `lato shards first run` (pid {first.pid} on " in err
        assert socket.gethostname() in err and "since 20" in err and "wait for it to finish" in err
        assert listing(out) == [LOCK_FILE] and lock_holder(str(out))["pid"] == first.pid
    finally:
        first.communicate("", timeout=30)
    assert listing(out) is None  # released: the folder it made, empty, is gone
    assert shards(out) == 0 and not (out / LOCK_FILE).exists()
    assert LOCK_FILE not in (out / "manifest.json").read_text()
    assert main(["verify", str(out)]) == 0


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_stale_lock_of_a_dead_process_is_taken_over_with_a_message(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    pid = _dead_pid()
    (out / LOCK_FILE).write_text(json.dumps({"host": socket.gethostname(), "pid": pid, "command": "lato shards old",
                                             "started": "2020-01-01 00:00:00 UTC"}))
    assert shards(out) == 0
    err = capsys.readouterr().err
    assert "took over the lock" in err and f"`lato shards old` (pid {pid} on" in err and "no longer running" in err
    assert not (out / LOCK_FILE).exists() and main(["verify", str(out)]) == 0


def test_a_lock_of_another_host_is_refused_with_how_to_remove_it(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    lock = out / LOCK_FILE
    lock.write_text(json.dumps({"host": "elsewhere.invalid", "pid": 1, "command": "lato lod x", "started": "t"}))
    assert main(["lod", str(FOX), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "on another host" in err and f"remove {str(lock)}" in err and "elsewhere.invalid" in err
    assert listing(out) == [LOCK_FILE]


def test_the_lock_is_released_after_a_failing_command(tmp_path, monkeypatch):
    out = tmp_path / "out"
    bad = tmp_path / "bad.jsonl"
    bad.write_text("[1, 2]\n")
    assert main(["lod", str(bad), "--out", str(out), "--quiet"]) == 2  # a bad manifest, after the lock was taken
    assert listing(out) is None
    import pipeline.run.runner

    def boom(*a, **k):
        assert lock_holder(str(out))["pid"] == os.getpid()  # held while the handler runs
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline.run.runner, "run", boom)
    out.mkdir()
    (out / "keep").mkdir()
    with pytest.raises(KeyboardInterrupt):
        shards(out, "--force")
    assert listing(out) == ["keep"]  # the lock is gone, the folder it did not make stays


def test_the_lock_is_exclusive_and_rank_0_alone_takes_it(tmp_path, monkeypatch):
    folder = str(tmp_path / "new" / "out")
    with OutputLock.acquire(folder, "lato one"):
        with pytest.raises(LockError, match="is being written by `lato one`"):
            OutputLock.acquire(folder, "lato two")
        check_output_folder(folder, kind_of("lod"), "`lato lod`")  # the lock is no one's output
    assert not (tmp_path / "new").exists()  # the folders the lock made, empty, are gone
    args = build_parser().parse_args(["lod", str(FOX), "--out", folder])
    monkeypatch.setenv("RANK", "1")
    with output_lock(args, ["lod"]):
        assert not os.path.exists(folder)
    monkeypatch.setenv("RANK", "0")
    with output_lock(args, ["lod"]):
        assert lock_holder(folder)["command"] == "lato lod"


def test_a_held_lock_is_no_file_of_the_dataset(dataset):
    from pipeline.format.verify import verify
    from pipeline.run.outdir import check_out_dir, foreign_files

    with OutputLock.acquire(str(dataset), "lato shards (writing)"):
        assert verify(str(dataset)) == [] and foreign_files(str(dataset)) == []
        check_out_dir(str(dataset), writes_shards=True, force=False)
        assert kind_of("shards").owns(LOCK_FILE)
    assert not (dataset / LOCK_FILE).exists()


RACE = """
import os, sys, time
from pipeline.format.lock import LockError, OutputLock
folder, seen, start = sys.argv[1], sys.argv[2], float(sys.argv[3])
time.sleep(max(0.0, start - time.time()))
try:
    lock = OutputLock.acquire(folder, "lato race", warn=lambda text: None)
except LockError:
    print("refused")
    open(os.path.join(seen, str(os.getpid())), "w").close()
else:
    print("got", flush=True)
    end = time.time() + 60
    while len(os.listdir(seen)) < 3 and time.time() < end:  # held until the others have tried
        time.sleep(0.05)
    lock.release()
"""


@pytest.mark.parametrize("stale", [False, True], ids=["free", "stale"])
def test_of_runs_starting_at_once_exactly_one_gets_the_lock(tmp_path, stale):
    import time

    out = tmp_path / "out"
    if stale:
        out.mkdir()
        (out / LOCK_FILE).write_text(json.dumps({"host": socket.gethostname(), "pid": _dead_pid(),
                                                 "command": "lato old", "started": "t"}))
    seen = tmp_path / "seen"
    seen.mkdir()
    start = str(time.time() + 2.0)
    runs = [subprocess.Popen([sys.executable, "-c", RACE, str(out), str(seen), start], cwd=REPO,
                             stdout=subprocess.PIPE, text=True) for _ in range(4)]
    said = sorted(r.communicate(timeout=120)[0].strip() for r in runs)
    assert said == ["got", "refused", "refused", "refused"]
    assert not (out / LOCK_FILE).exists()


def test_sigterm_releases_the_lock(tmp_path):
    # a batch system's time limit or a plain `kill`: the run unwinds, its lock is gone, exit 143
    import signal
    import time

    out = tmp_path / "out"
    run = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "shards", str(SAMPLE_CORPUS), "--out", str(out),
                            "--workers", "0", "--quiet"], cwd=REPO, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / LOCK_FILE).exists() and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert (out / LOCK_FILE).exists(), "the run never took its lock"
        run.send_signal(signal.SIGTERM)
        _, err = run.communicate(timeout=120)
    finally:
        run.kill()
    assert run.returncode == 143, err
    assert not (out / LOCK_FILE).exists() and "Traceback" not in err


def test_a_swallowed_sigterm_still_stops_the_run_at_the_next_task(monkeypatch):
    # the handler's SystemExit can land inside code that swallows it (a destructor, a library's broad
    # except): the stop it requested is seen by the task loop, which exits with the same status
    from pipeline.run import executors

    monkeypatch.setitem(executors._STOP, "status", None)
    ran = []

    def task(item):
        ran.append(item)
        if item == 1:
            try:
                executors.request_stop(143)
                raise SystemExit(143)
            except SystemExit:
                pass  # swallowed
        return item

    with pytest.raises(SystemExit) as stopped:
        list(executors.LocalExecutor().map_unordered(task, range(5)))
    assert stopped.value.code == 143 and ran == [0, 1]
    with pytest.raises(SystemExit):
        list(executors.LocalExecutor().map_dynamic(task, iter(range(5)).__next__))
