"""Bad input through the whole CLI: one line ``error: ...``, exit code 1, no traceback, inputs untouched.

Commands x bad inputs (missing file, directory, binary file, empty file, not
UTF-8), bad numbers, outputs that would destroy an input or an existing file,
damaged logs (bytes of a synthetic log flipped, a chunk length corrupted, the
file cut off, a foreign MCAP file, a non-MCAP file), `run --check` against a
DBC or an interface the daemon could not use.  Most cases call
``hexapose.daemon.cli.main(argv)`` in-process; a few run the real command in a
subprocess (with a timeout) to check the exit codes the shell sees.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import pytest

from hexapose.daemon.cli import exitcodes, main
from hexapose.replay.scan import scan

ROOT = Path(__file__).resolve().parent.parent
HEXAPOSE = [sys.executable, "-m", "hexapose.daemon"]
TIMEOUT = 120  # s, for every subprocess: nothing may hang


@dataclass
class Result:
    code: int
    out: str
    err: str

    @property
    def lines(self) -> list[str]:
        return [line for line in self.err.splitlines() if line.strip()]


def cli(argv: list[str], stdin: str = "") -> Result:
    """main(argv) in-process; any exception escaping it fails the test (a traceback for the user)."""
    out, err = io.StringIO(), io.StringIO()
    old_stdin = sys.stdin
    sys.stdin = io.StringIO(stdin)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(argv)
    finally:
        sys.stdin = old_stdin
    return Result(code, out.getvalue(), err.getvalue())


def tree_state(*dirs: Path) -> dict[str, str]:
    """sha256 of every file under `dirs` (symlinks as their target name): inputs unchanged, no partial output."""
    state: dict[str, str] = {}
    for d in dirs:
        for p in sorted(d.rglob("*")):
            if p.is_symlink():
                state[str(p)] = "link:" + os.readlink(p)
            elif p.is_file():
                state[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
            elif p.is_dir():
                state[str(p)] = "dir"
    return state


def assert_one_error(r: Result) -> None:
    assert r.code == exitcodes.EXIT_ERROR, (r.code, r.err)
    assert "Traceback" not in r.err, r.err
    assert len(r.lines) == 1 and r.lines[0].startswith("error: "), r.err


# --------------------------------------------------------------------------- the files


@dataclass
class Files:
    root: Path
    good: Path  # a finished synthetic log
    chunks: list[Any]  # its ChunkInfo list
    candump: Path
    measurement: Path
    config: Path  # a daemon config on a virtual bus
    bad: dict[str, Path]  # kind -> a bad input file
    logs: dict[str, Path]  # kind -> a damaged log
    out: Path  # an empty directory for outputs


def _flip(data: bytes, at: int) -> bytes:
    b = bytearray(data)
    b[at] ^= 0x5A
    return bytes(b)


def _rechunk(src: Path, dst: Path, chunk_size: int = 24 * 1024) -> None:
    """The same log with small chunks (the recorder closes chunks by wall-clock time, which is not
    deterministic for a synthetic log): same schemas, channels (ids and metadata), attachments,
    metadata and messages, in file order."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with src.open("rb") as fi, dst.open("wb") as fo:
        r = make_reader(fi)
        summary = r.get_summary()
        assert summary is not None
        w = Writer(fo, chunk_size=chunk_size)
        w.start(profile="", library="hexapose test")
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        for a in r.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for sid in sorted(summary.schemas):
            sc = summary.schemas[sid]
            assert w.register_schema(sc.name, sc.encoding, sc.data) == sid
        for cid in sorted(summary.channels):
            ch = summary.channels[cid]
            assert w.register_channel(ch.topic, ch.message_encoding, ch.schema_id, dict(ch.metadata)) == cid
        for _, ch, msg in r.iter_messages(log_time_order=False):
            w.add_message(ch.id, msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Files:
    from hexapose.replay.synth import make_log
    from hexapose.solvers.geometry import example_path

    root = tmp_path_factory.mktemp("bad-input")
    src, _, _ = make_log(root / "rec", seconds=1.2, rate=250, encoding="json")  # one message per record: many small chunks to damage
    good = root / "good.mcap"
    _rechunk(src, good)
    shutil.rmtree(root / "rec")
    s = scan(good)
    chunks = list(s.chunks)
    s.close()
    assert len(chunks) >= 6
    candump = root / "capture.log"
    assert cli(["replay", "export", str(good), "--candump", str(candump)]).code == 0
    measurement = root / "m.json"
    shutil.copy(str(example_path("general-6-6")).replace(".toml", ".measurement.json"), measurement)
    config = root / "virtual.toml"
    config.write_text('[bus]\ninterface = "virtual"\nchannel = "bad-input"\n[geometry]\nexample = "general-6-6"\n[recording]\nenabled = false\n')

    bad = {
        "missing": root / "no-such-file.toml",
        "directory": root / "a-directory",
        "binary": root / "binary.bin",
        "empty": root / "empty.txt",
        "not-utf8": root / "latin1.txt",
    }
    bad["directory"].mkdir()
    bad["binary"].write_bytes(bytes(range(256)) * 8)
    bad["empty"].write_bytes(b"")
    bad["not-utf8"].write_bytes(b'name = "Gr\xfcn"\n# \xff\xfe\n')

    data = good.read_bytes()
    mid = chunks[len(chunks) // 2]
    logs = {
        "flipped-chunk-byte": _flip(data, mid.data_start + mid.data_len // 2),
        "flipped-chunk-start": _flip(data, mid.data_start + 3),
        "corrupt-chunk-length": _flip(data, mid.start + 2),
        "huge-chunk-length": _flip(data, mid.start + 7),
        "flipped-chunk-crc": _flip(data, mid.start + 9 + 24),
        "flipped-compression": _flip(data, mid.start + 9 + 33),
        "flipped-index": _flip(data, mid.index_range[0] + 9 + 6 + 8 * 3),
        "flipped-index-length": _flip(data, mid.index_range[0] + 2),
        "flipped-last-chunk": _flip(data, chunks[-1].data_start + chunks[-1].data_len // 3),
        "truncated": data[: mid.start + (mid.end - mid.start) // 2],
        "missing-index-record": data[: mid.index_range[0]] + data[mid.index_range[0] + 9 + int.from_bytes(data[mid.index_range[0] + 1 : mid.index_range[0] + 9], "little") :],
    }
    paths = {}
    for name, b in logs.items():
        paths[name] = root / f"{name}.mcap"
        paths[name].write_bytes(b)
    out = root / "out"
    out.mkdir()
    return Files(root, good, chunks, candump, measurement, config, bad, paths, out)


@pytest.fixture
def f(files: Files) -> Any:
    """The files, with a check after the test that no input changed and no output was left in out/."""
    for p in files.out.iterdir():
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    before = tree_state(files.root)
    yield files
    after = tree_state(files.root)
    assert after == before, sorted(set(after.items()) ^ set(before.items()))


# --------------------------------------------------------------------------- 1. bad input files

BAD_KINDS = ["missing", "directory", "binary", "empty", "not-utf8"]


def _o(f: Files, name: str) -> str:
    return str(f.out / name)


# command -> argv with the bad file in one place.  "empty" is a valid (but wrong) input for some: they must still fail.
INPUT_COMMANDS: dict[str, Callable[[Files, str], list[str]]] = {
    "solve --geometry": lambda f, x: ["solve", "--geometry", x, "--input", str(f.measurement)],
    "solve --input": lambda f, x: ["solve", "--geometry", "general-6-6", "--input", x],
    "run --check --config": lambda f, x: ["run", "--check", "--config", x],
    "dbc load --dbc": lambda f, x: ["dbc", "load", "--dbc", x],
    "dbc load --geometry": lambda f, x: ["dbc", "load", "--geometry", x],
    "dbc messages --dbc": lambda f, x: ["dbc", "messages", "--dbc", x],
    "replay info": lambda f, x: ["replay", "info", x],
    "replay solve": lambda f, x: ["replay", "solve", x, "--out", _o(f, "s.csv")],
    "replay solve --geometry": lambda f, x: ["replay", "solve", str(f.good), "--geometry", x, "--out", _o(f, "s.csv")],
    "replay export": lambda f, x: ["replay", "export", x, "--csv", _o(f, "e.csv"), "--candump", _o(f, "e.log")],
    "replay play": lambda f, x: ["replay", "play", x, "-i", "virtual", "-c", "bad-input-play"],
    "replay import": lambda f, x: ["replay", "import", x, "--geometry", "general-6-6", "-o", _o(f, "i.mcap")],
    "replay import --geometry": lambda f, x: ["replay", "import", str(f.candump), "--geometry", x, "-o", _o(f, "i.mcap")],
    "replay import --dbc": lambda f, x: ["replay", "import", str(f.candump), "--geometry", "general-6-6", "--dbc", x, "-o", _o(f, "i.mcap")],
    "replay recover": lambda f, x: ["replay", "recover", x, "-o", _o(f, "r.mcap")],
    "bench --compare": lambda f, x: ["bench", "--compare", x, x],
    "bench --report": lambda f, x: ["bench", "--report", x],
    "sim --geometry": lambda f, x: ["sim", "-i", "virtual", "-c", "bad-input-sim", "--samples", "2", "--fast", "--geometry", x],
    "sim --dbc": lambda f, x: ["sim", "-i", "virtual", "-c", "bad-input-sim", "--samples", "2", "--fast", "--dbc", x],
    "sim --trajectory csv:": lambda f, x: ["sim", "-i", "virtual", "-c", "bad-input-sim", "--samples", "2", "--fast", "--trajectory", "csv:" + x],
    "accuracy --geometry": lambda f, x: ["accuracy", "--geometry", x, "--samples", "10", "--out", _o(f, "acc")],
    "calibrate LOG": lambda f, x: ["calibrate", x, "--geometry", "general-6-6", "--out", _o(f, "c.toml")],
    "calibrate --geometry": lambda f, x: ["calibrate", str(f.good), "--geometry", x, "--out", _o(f, "c.toml")],
    "calibrate plan --geometry": lambda f, x: ["calibrate", "plan", "--geometry", x, "--poses", "10", "--out", _o(f, "p.csv")],
}


@pytest.mark.parametrize("kind", BAD_KINDS)
@pytest.mark.parametrize("command", list(INPUT_COMMANDS))
def test_bad_input_file(f: Files, command: str, kind: str) -> None:
    r = cli(INPUT_COMMANDS[command](f, str(f.bad[kind])))
    assert_one_error(r)
    if kind != "missing":  # the message names the file it could not use
        assert str(f.bad[kind]) in r.err or "measurement" in r.err, r.err


# --------------------------------------------------------------------------- 2. bad numbers and usage errors

BAD_ARGS: list[list[str]] = [
    ["status", "--timeout", "-1"],
    ["status", "--timeout", "nan"],
    ["status", "--timeout", "0"],
    ["status", "--watch", "0"],
    ["status", "--watch", "inf"],
    ["status", "--bogus"],
    ["replay", "play", "{good}", "--speed", "nan", "-i", "virtual", "-c", "x"],
    ["replay", "play", "{good}", "--speed", "0", "-i", "virtual", "-c", "x"],
    ["replay", "play", "{good}", "--speed", "-2", "-i", "virtual", "-c", "x"],
    ["replay", "info", "{good}", "--gap", "-1"],
    ["replay", "info", "{good}", "--gap", "nan"],
    ["replay", "import", "{candump}", "--geometry", "general-6-6", "-o", "{out}/i.mcap", "--rate", "nan"],
    ["replay", "import", "{candump}", "--geometry", "general-6-6", "-o", "{out}/i.mcap", "--rate", "0"],
    ["replay", "frobnicate"],
    ["replay"],
    ["dbc", "load", "--rate", "nan"],
    ["dbc", "load", "--rate", "inf"],
    ["dbc", "load", "--rate", "-500"],
    ["dbc", "load", "--bitrate", "0"],
    ["dbc", "load", "--bitrate", "-1"],
    ["dbc", "load", "--bitrate", "1e6"],
    ["dbc", "load", "--fd", "--data-bitrate", "0"],
    ["dbc", "load", "--sensors", "L1,t9_9"],
    ["run", "--config", "{config}", "--duration", "nan"],
    ["run", "--config", "{config}", "--duration", "-3"],
    ["run", "--config", "{config}", "--duration", "0"],
    ["sim", "-i", "virtual", "-c", "x", "--rate", "0"],
    ["sim", "-i", "virtual", "-c", "x", "--rate", "nan"],
    ["sim", "-i", "virtual", "-c", "x", "--samples", "-3"],
    ["sim", "-i", "virtual", "-c", "x", "--duration", "inf"],
    ["sim", "-i", "virtual", "-c", "x", "--jitter", "-1"],
    ["sim", "-i", "virtual", "-c", "x", "--bitrate", "0", "--samples", "1"],
    ["sim", "-i", "virtual", "-c", "x", "--encoder-bits", "0"],
    ["demo", "--duration", "nan"],
    ["demo", "--rate", "0"],
    ["accuracy", "--geometry", "general-6-6", "--grid", "0"],
    ["accuracy", "--geometry", "general-6-6", "--samples", "-5"],
    ["accuracy", "--geometry", "general-6-6", "--samples", "5"],
    ["accuracy", "--geometry", "general-6-6", "--encoder-bias", "nan"],
    ["accuracy", "--geometry", "general-6-6", "--box", "0.1,0.1,nan,0,0,0"],
    ["bench", "nosuchsuite"],
    ["calibrate", "{good}", "--out", "{out}/c.toml", "--holdout", "nan"],
    ["calibrate", "plan", "--geometry", "general-6-6", "--poses", "-3", "--out", "{out}/p.csv"],
    ["calibrate", "plan", "--geometry", "general-6-6", "--poses", "10", "--out", "{out}/p.csv", "--dwell", "nan"],
    ["fleet", "summary", "{good}", "--gap", "nan"],
    ["fleet", "calibrate", "{good}", "--drift-sigma", "-1"],
    ["fleet", "frobnicate"],
    ["live", "--port", "-1"],
    ["live", "--bogus"],
    ["docs", "generate", "--bogus"],
    ["solve", "--geometry", "general-6-6"],  # no measurement on stdin
    ["solve", "--geometry", "general-6-6", "--legs", "x,y", "--input", "{measurement}"],
    [],
    ["--no-such-flag"],
]


@pytest.mark.parametrize("argv", BAD_ARGS, ids=[" ".join(a) or "(nothing)" for a in BAD_ARGS])
def test_bad_argument(f: Files, argv: list[str]) -> None:
    sub = {"good": str(f.good), "candump": str(f.candump), "out": str(f.out), "config": str(f.config), "measurement": str(f.measurement)}
    r = cli([a.format(**sub) for a in argv])
    assert_one_error(r)


# --------------------------------------------------------------------------- 3. outputs never touch inputs

# command -> (argv with the output in one place, the input it reads)
OUTPUT_COMMANDS: dict[str, Callable[[Files, str], list[str]]] = {
    "replay solve --out csv": lambda f, o: ["replay", "solve", str(f.good), "--out", o],
    "replay export --csv": lambda f, o: ["replay", "export", str(f.good), "--csv", o],
    "replay export --candump": lambda f, o: ["replay", "export", str(f.good), "--candump", o],
    "replay recover -o": lambda f, o: ["replay", "recover", str(f.good), "-o", o],
    "replay import -o": lambda f, o: ["replay", "import", str(f.candump), "--geometry", "general-6-6", "-o", o],
    "bench --json": lambda f, o: ["bench", "solvers", "--quick", "--json", o],
    "sim --truth": lambda f, o: ["sim", "-i", "virtual", "-c", "bad-output-sim", "--samples", "2", "--fast", "--truth", o],
    "calibrate --out": lambda f, o: ["calibrate", str(f.good), "--out", o],
    "calibrate plan --out": lambda f, o: ["calibrate", "plan", "--geometry", "general-6-6", "--poses", "10", "--out", o],
}
INPUT_OF = {"replay import -o": "candump"}


def _output_path(f: Files, command: str, kind: str) -> tuple[str, bool]:
    """(output path, whether --force is given) for one kind of bad output."""
    src = f.candump if INPUT_OF.get(command) == "candump" else f.good
    suffix = ".csv" if "csv" in command or "plan" in command else ".json" if "json" in command else ".jsonl" if "truth" in command else ".toml" if "calibrate" in command else ".mcap"
    if kind == "same-as-input":
        return str(src), True
    if kind in ("hard-link", "symlink"):
        link = f.out / f"link-{kind}{suffix}"
        os.link(src, link) if kind == "hard-link" else link.symlink_to(src)
        return str(link), True
    if kind == "exists":
        p = f.out / f"old{suffix}"
        p.write_text("an earlier result\n")
        return str(p), False
    if kind == "missing-dir":
        return str(f.out / "no-such-dir" / f"x{suffix}"), True
    if kind == "directory":
        return str(f.out), True
    raise AssertionError(kind)


OUTPUT_KINDS = ["same-as-input", "hard-link", "symlink", "exists", "missing-dir", "directory"]


# bench and sim read no input file: "its input" (and links to it) mean nothing there
NO_INPUT = ("bench --json", "sim --truth", "calibrate plan --out")
def _output_cases() -> list[tuple[str, str]]:
    return [(c, k) for c in OUTPUT_COMMANDS for k in OUTPUT_KINDS if not (c in NO_INPUT and k in ("same-as-input", "hard-link", "symlink"))]


@pytest.mark.parametrize("command, kind", _output_cases())
def test_bad_output_refused(files: Files, command: str, kind: str) -> None:
    """Refused before any work; nothing written, nothing removed (the links and the old file are left as they were)."""
    for p in files.out.iterdir():
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    out, force = _output_path(files, command, kind)
    before = tree_state(files.root)
    r = cli(OUTPUT_COMMANDS[command](files, out) + (["--force"] if force else []))
    assert_one_error(r)
    assert tree_state(files.root) == before


def test_sim_truth_may_not_be_its_geometry(f: Files, tmp_path: Path) -> None:
    from hexapose.solvers.geometry import example_path

    g = tmp_path / "g.toml"
    shutil.copy(example_path("general-6-6"), g)
    before = g.read_bytes()
    r = cli(["sim", "-i", "virtual", "-c", "x", "--samples", "2", "--fast", "--geometry", str(g), "--truth", str(g), "--force"])
    assert_one_error(r)
    assert g.read_bytes() == before


def test_force_replaces_an_existing_output_atomically(f: Files) -> None:
    out = f.out / "e.csv"
    out.write_text("old\n")
    r = cli(["replay", "export", str(f.good), "--csv", str(out), "--force"])
    assert r.code == 0, r.err
    rows = list(csv.reader(out.open()))
    assert rows[0][0] == "t_ns" and len(rows) > 100
    assert sorted(p.name for p in f.out.iterdir()) == ["e.csv"]  # no temporary file left
    out.unlink()


def test_accuracy_out_refuses_an_earlier_study_without_force(f: Files) -> None:
    d = f.out / "acc"
    d.mkdir()
    (d / "accuracy.json").write_text("{}")
    r = cli(["accuracy", "--geometry", "general-6-6", "--samples", "10", "--out", str(d)])
    assert_one_error(r)
    assert "--force" in r.err and (d / "accuracy.json").read_text() == "{}"
    shutil.rmtree(d)


def test_recover_onto_a_hard_link_of_its_input_in_a_subprocess(f: Files) -> None:
    """The reported SIGBUS: the output opened for writing truncated the mapped input.  Now refused, input intact."""
    link = f.out / "link.mcap"
    os.link(f.good, link)
    p = subprocess.run(HEXAPOSE + ["replay", "recover", str(f.good), "-o", str(link), "--force"], capture_output=True, text=True, timeout=TIMEOUT)
    assert p.returncode == 1 and p.returncode != -signal.SIGBUS, p.stderr
    assert p.stderr.startswith("error: ") and "same file as the input" in p.stderr
    link.unlink()


# --------------------------------------------------------------------------- 4. damaged logs

DAMAGED = ["flipped-chunk-byte", "flipped-chunk-start", "corrupt-chunk-length", "huge-chunk-length", "flipped-chunk-crc",
           "flipped-compression", "flipped-index", "flipped-index-length", "flipped-last-chunk", "truncated", "missing-index-record"]


NOTHING_LOST = ("flipped-index", "flipped-index-length", "missing-index-record")  # a damaged message index: the chunk itself is whole


def _csv_rows(path: Path) -> list[tuple[str, ...]]:
    with path.open(newline="") as fh:
        return [tuple(r) for r in csv.reader(fh)]


@pytest.fixture(scope="module")
def good_export(files: Files, tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[tuple[str, ...]]]:
    d = tmp_path_factory.mktemp("good-export")
    assert cli(["replay", "export", str(files.good), "--csv", str(d / "e.csv"), "--candump", str(d / "e.log")]).code == 0
    assert cli(["replay", "solve", str(files.good), "--out", str(d / "s.csv")]).code == 0
    return {"e.csv": _csv_rows(d / "e.csv"), "e.log": [tuple([x]) for x in (d / "e.log").read_text().splitlines()], "s.csv": _csv_rows(d / "s.csv")}


def _warning(r: Result) -> str:
    assert r.code == 0, r.err
    assert "Traceback" not in r.err
    warnings = [line for line in r.lines if line.startswith("warning: ")]
    assert len(warnings) == 1, r.err
    return warnings[0]


@pytest.mark.parametrize("damage", DAMAGED)
def test_damaged_log_info_says_what_it_skipped(f: Files, damage: str) -> None:
    r = cli(["replay", "info", str(f.logs[damage]), "--json"])
    w = _warning(r)
    assert str(f.logs[damage]) in w
    import json

    info = json.loads(r.out)
    offsets = [d["offset"] for d in info["damage"]]
    if damage == "truncated":
        assert "not finished" in w and not info["finished"] and not offsets
    elif damage in ("flipped-index", "missing-index-record"):
        assert "message index" in w and "nothing lost" in w and info["rebuilt_indexes"] == 1
    else:
        assert " at byte " in w and "skipped" in w and offsets
        mid = f.chunks[len(f.chunks) // 2]
        where = f.chunks[-1] if damage == "flipped-last-chunk" else mid
        if damage.startswith("flipped-index"):
            assert offsets[0] == where.index_range[0]  # the message index record right after the chunk
        else:
            assert offsets[0] == where.start and info["damage"][0]["chunk"] == f.chunks.index(where) + 1
            assert info["chunks"] == len(f.chunks) - 1  # exactly the damaged chunk is left out


@pytest.mark.parametrize("damage", DAMAGED)
def test_damaged_log_export_and_solve_never_change_a_value(f: Files, damage: str, good_export: dict[str, list[tuple[str, ...]]]) -> None:
    """Every row written from a damaged log is a row of the undamaged log's output (values never silently changed)."""
    log = f.logs[damage]
    r = cli(["replay", "export", str(log), "--csv", str(f.out / "e.csv"), "--candump", str(f.out / "e.log")])
    _warning(r)
    rows = _csv_rows(f.out / "e.csv")
    assert rows[0] == good_export["e.csv"][0] and set(rows) <= set(good_export["e.csv"])
    assert 0 < len(rows) <= len(good_export["e.csv"])
    frames = [tuple([x]) for x in (f.out / "e.log").read_text().splitlines()]
    assert set(frames) <= set(good_export["e.log"]) and frames
    r = cli(["replay", "solve", str(log), "--out", str(f.out / "s.csv")])
    _warning(r)
    solved = _csv_rows(f.out / "s.csv")
    good_solved = {row[:2]: row for row in good_export["s.csv"]}  # (newest_rx_ns, sample) -> row
    assert solved[0] == good_export["s.csv"][0] and len(solved) > 1
    for row in solved[1:]:
        g = good_solved[row[:2]]
        assert row[:11] == g[:11]  # the re-solved pose: identical
        assert row[11:] == g[11:] or not any(row[11:]), row  # the recorded one: identical, or lost with its chunk
    if damage in NOTHING_LOST:  # the index is rebuilt from the chunk
        assert len(rows) == len(good_export["e.csv"]) and len(solved) == len(good_export["s.csv"])
    for p in f.out.iterdir():
        p.unlink()


@pytest.mark.parametrize("damage", DAMAGED)
def test_damaged_log_recover_never_copies_a_damaged_chunk(f: Files, damage: str) -> None:
    from mcap.reader import make_reader

    out = f.out / "fixed.mcap"
    r = cli(["replay", "recover", str(f.logs[damage]), "-o", str(out)])
    assert r.code == 0 and "Traceback" not in r.err, r.err
    s = scan(out)
    try:
        assert s.finished and not s.damage and s.bad_chunks == 0  # every chunk of the output passes its CRC
        with out.open("rb") as fh:
            n = sum(1 for _ in make_reader(fh).iter_messages())
        assert n == s.messages > 0
        if damage in NOTHING_LOST:
            assert s.messages == sum(c.messages for c in f.chunks)
        elif damage != "truncated":
            assert s.messages < sum(c.messages for c in f.chunks)  # the damaged chunk is not there
    finally:
        s.close()
    out.unlink()


@pytest.mark.parametrize("seed", range(12))
def test_random_flipped_bytes_never_change_an_exported_value(f: Files, seed: int, good_export: dict[str, list[tuple[str, ...]]]) -> None:
    """A byte flipped anywhere in the data section: export either warns or writes exactly the good rows."""
    import random

    rng = random.Random(seed)
    data = bytearray(f.good.read_bytes())
    at = rng.randrange(8, f.chunks[-1].end)
    data[at] ^= rng.randrange(1, 256)
    log = f.out / "flipped.mcap"
    log.write_bytes(bytes(data))
    r = cli(["replay", "export", str(log), "--csv", str(f.out / "e.csv")])
    assert "Traceback" not in r.err
    if r.code == 1:  # cannot go on: the error, after the warning on what is damaged
        assert r.lines[-1].startswith("error: ") and all(line.startswith("warning: ") for line in r.lines[:-1]), r.err
    else:
        rows = _csv_rows(f.out / "e.csv")
        assert set(rows) <= set(good_export["e.csv"])
        if not any(line.startswith("warning: ") for line in r.lines):
            assert rows == good_export["e.csv"], f"byte {at}: rows changed without a warning"
    for p in f.out.iterdir():
        p.unlink()


def _foreign_mcap(path: Path, encoding: str) -> None:
    import json

    from mcap.writer import Writer

    with path.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="another tool")
        sid = w.register_schema("other.Thing", "jsonschema" if encoding == "json" else "protobuf", b"{}")
        for topic in ("/hexapose/solution", "/can/rx"):
            cid = w.register_channel(topic, encoding, sid)
            for i in range(100):
                w.add_message(cid, i * 1000, json.dumps({"foo": i}).encode(), i * 1000)
        w.finish()


@pytest.mark.parametrize("encoding", ["json", "protobuf"])
@pytest.mark.parametrize("action", ["info", "solve", "export"])
def test_foreign_mcap_with_hexapose_topic_names_is_refused(f: Files, tmp_path: Path, encoding: str, action: str) -> None:
    log = tmp_path / "foreign.mcap"
    _foreign_mcap(log, encoding)
    argv = ["replay", action, str(log)] + (["--csv", str(f.out / "e.csv")] if action == "export" else [])
    r = cli(argv)
    assert_one_error(r)
    assert "not a hexapose log" in r.err and "/hexapose/solution" in r.err


# --------------------------------------------------------------------------- 5. run --check


def _dbc_without(message_id: int, path: Path) -> Path:
    import re

    out, skip = [], False
    for line in (ROOT / "dbc" / "hexapose.dbc").read_text().splitlines():
        if line.startswith(f"BO_ {message_id} "):
            skip = True
            continue
        if skip and not line.strip():
            skip = False
            continue
        if skip or (re.search(rf"\b{message_id}\b", line) and not line.startswith("BO_")):
            continue
        out.append(line)
    path.write_text("\n".join(out) + "\n")
    return path


def _config(path: Path, *, interface: str = "virtual", channel: str = "x", dbc: Path | None = None) -> Path:
    path.write_text(
        f'[bus]\ninterface = "{interface}"\nchannel = "{channel}"\n' + (f'dbc = "{dbc}"\n' if dbc else "") + '[geometry]\nexample = "general-6-6"\n'
    )
    return path


def _no_such_interface() -> str:
    import socket

    for k in range(100):
        name = f"hxpnone{k}"
        try:
            socket.if_nametoindex(name)
        except OSError:
            return name
    raise AssertionError("every test name exists")  # pragma: no cover


RUN_CHECK_CASES = {
    "garbage DBC": lambda d: _config(d / "c.toml", dbc=d / "garbage.dbc"),
    "CAN FD DBC in a classic profile": lambda d: _config(d / "c.toml", dbc=ROOT / "dbc" / "hexapose_fd.dbc"),
    "DBC without the encoders the geometry needs": lambda d: _config(d / "c.toml", dbc=_dbc_without(0x110, d / "other.dbc")),
    "nonexistent CAN interface": lambda d: _config(d / "c.toml", interface="socketcan", channel=_no_such_interface()),
    "network interface that is not CAN": lambda d: _config(d / "c.toml", interface="socketcan", channel="lo"),
}


@pytest.mark.parametrize("case", list(RUN_CHECK_CASES))
def test_run_check_rejects_what_run_could_not_use(tmp_path: Path, case: str) -> None:
    (tmp_path / "garbage.dbc").write_text("VERSION nonsense {{{ BO_ 12 x\n")
    if case == "network interface that is not CAN" and not Path("/sys/class/net/lo").exists():
        pytest.skip("no /sys/class/net/lo on this machine")
    cfg = RUN_CHECK_CASES[case](tmp_path)
    r = cli(["run", "--check", "--config", str(cfg)])
    assert_one_error(r)


@pytest.mark.parametrize("case", ["garbage DBC", "CAN FD DBC in a classic profile", "DBC without the encoders the geometry needs"])
def test_run_itself_rejects_a_dbc_it_could_not_use(tmp_path: Path, case: str) -> None:
    # Not only --check: `run` stops with the same one-line error before it opens the bus.
    (tmp_path / "garbage.dbc").write_text("VERSION nonsense {{{ BO_ 12 x\n")
    cfg = RUN_CHECK_CASES[case](tmp_path)
    r = cli(["run", "--config", str(cfg), "--duration", "0.2"])
    assert_one_error(r)
    assert "bus.dbc" in r.err or ".dbc" in r.err, r.err  # the DBC's own error, not a later one


def test_run_check_passes_a_usable_configuration(tmp_path: Path) -> None:
    r = cli(["run", "--check", "--config", str(_config(tmp_path / "c.toml"))])
    assert r.code == 0 and '"interface": "virtual"' in r.out, r.err


# --------------------------------------------------------------------------- 6. exit codes as the shell sees them


SUBPROCESS_CASES = [
    (["status", "--bogus"], exitcodes.EXIT_ERROR),
    (["status", "--timeout", "-1"], exitcodes.EXIT_ERROR),
    (["replay", "info", "{binary}"], exitcodes.EXIT_ERROR),
    (["replay", "solve", "{good}", "--out", "{good}", "--force"], exitcodes.EXIT_ERROR),
    (["dbc", "load", "--bitrate", "0"], exitcodes.EXIT_ERROR),
    (["dbc", "load", "--rate", "5000"], exitcodes.EXIT_OVER_BUDGET),
    (["dbc", "load", "--rate", "100"], exitcodes.EXIT_OK),
]


@pytest.mark.parametrize("argv, code", SUBPROCESS_CASES, ids=[" ".join(a) for a, _ in SUBPROCESS_CASES])
def test_real_exit_codes(files: Files, argv: list[str], code: int) -> None:
    sub = {"binary": str(files.bad["binary"]), "good": str(files.good)}
    p = subprocess.run(HEXAPOSE + [a.format(**sub) for a in argv], capture_output=True, text=True, timeout=TIMEOUT)
    assert p.returncode == code, p.stderr
    assert "Traceback" not in p.stderr
    if code == exitcodes.EXIT_ERROR:
        assert p.stderr.startswith("error: ") and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_broken_pipe_is_one_line_and_exit_1() -> None:
    """`hexapose ... | head`: the reader goes away; one line on stderr, exit 1, no 'Exception ignored' noise."""
    p = subprocess.Popen(HEXAPOSE + ["dbc", "load", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()  # before the command writes anything
    err = p.stderr.read().decode()
    assert p.wait(timeout=TIMEOUT) == exitcodes.EXIT_ERROR, err
    assert err.strip().splitlines() == ["error: output closed before the command finished (broken pipe)"], err


def test_debug_keeps_the_traceback(files: Files) -> None:
    p = subprocess.run(HEXAPOSE + ["--debug", "replay", "info", str(files.bad["binary"])], capture_output=True, text=True, timeout=TIMEOUT)
    assert p.returncode != 0 and "Traceback" in p.stderr and "LogError" in p.stderr


def test_exit_code_page_is_generated_from_the_table() -> None:
    page = (ROOT / "docs" / "exit-codes.md").read_text()
    assert page == exitcodes.markdown(), "regenerate: python -m hexapose.daemon.cli.exitcodes > docs/exit-codes.md"
    codes = [e.code for e in exitcodes.TABLE]
    assert len(codes) == len(set(codes))
