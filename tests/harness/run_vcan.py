#!/usr/bin/env python3
"""Run the tests marked ``vcan`` on a real SocketCAN ``vcan0``.

Where, in order of preference:

1. **host**: ``vcan0`` already exists on the host, or ``ip link add dev vcan0
   type vcan`` works (root and a kernel with vcan): run ``pytest -m vcan tests``
   directly.
2. **uml**: otherwise boot User-Mode Linux (Debian's ``user-mode-linux``
   package) with the host's root filesystem as hostfs, load the CAN modules
   (can, can-raw, can-bcm, can-dev, vcan), create vcan0 and run the same pytest
   command inside the guest with this interpreter.  The guest's console is
   streamed to stdout, so the pytest summary line appears in CI logs; the exit
   code comes back through a file (the guest's own exit status does not).  On
   hosts whose XSAVE area is larger than UML 6.1 expects (AVX-512, AMX) an
   LD_PRELOAD shim (``uml_xstate_shim.c``, built with the host's C compiler)
   keeps UML's ptrace FPU calls working.  UML syscalls are slow (~0.3 ms per
   vcan round trip): it checks correctness, not timing.
3. **skip**: neither is possible: print why and exit 0 -- except when
   ``CI=true``, where skipping is a failure (exit 1).

Usage: ``python tests/harness/run_vcan.py [--mode auto|host|uml] [--timeout S] [-- PYTEST_ARGS...]``.
Exit code: pytest's (0 all passed), 1 on failure, skip-in-CI or timeout.
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
MODULES = ("net/can/can.ko", "net/can/can-raw.ko", "net/can/can-bcm.ko", "drivers/net/can/dev/can-dev.ko", "drivers/net/can/vcan.ko")
UML_MODULES = Path("/usr/lib/uml/modules")
MARKER = "hexapose-vcan-guest:"


def say(msg: str) -> None:
    print(f"[run_vcan] {msg}", flush=True)


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def pytest_cmd(python: str, extra: list[str], basetemp: Path | None = None) -> list[str]:
    cmd = [python, "-m", "pytest", "-m", "vcan", "-p", "no:cacheprovider", "--color=no", "-q", "-rs"]
    if basetemp is not None:
        cmd.append(f"--basetemp={basetemp}")
    return cmd + (extra or ["tests"])


# ----------------------------------------------------------------------------- host


def host_vcan() -> tuple[bool, str]:
    """(usable, reason).  Creates vcan0 on the host when it can."""
    if platform.system() != "Linux":
        return False, f"host is {platform.system()}, not Linux"
    if Path("/sys/class/net/vcan0").exists():
        subprocess.run(["ip", "link", "set", "up", "vcan0"], capture_output=True)
        return True, "vcan0 exists on the host"
    if shutil.which("ip") is None:
        return False, "no 'ip' command (iproute2)"
    r = subprocess.run(["ip", "link", "add", "dev", "vcan0", "type", "vcan"], capture_output=True, text=True)
    if r.returncode != 0:
        if shutil.which("modprobe"):
            subprocess.run(["modprobe", "vcan"], capture_output=True)
            r = subprocess.run(["ip", "link", "add", "dev", "vcan0", "type", "vcan"], capture_output=True, text=True)
    if r.returncode != 0:
        return False, f"cannot create vcan0 on the host: {(r.stderr or r.stdout).strip()}"
    up = subprocess.run(["ip", "link", "set", "up", "vcan0"], capture_output=True, text=True)
    if up.returncode != 0:
        return False, f"cannot bring vcan0 up: {up.stderr.strip()}"
    return True, "created vcan0 on the host"


def run_host(extra: list[str], timeout: float) -> int:
    cmd = pytest_cmd(sys.executable, extra)
    say("running on the host: " + " ".join(shlex.quote(c) for c in cmd))
    try:
        return subprocess.run(cmd, cwd=ROOT, timeout=timeout).returncode
    except subprocess.TimeoutExpired:
        say(f"timeout after {timeout:.0f} s")
        return 1


# ----------------------------------------------------------------------------- UML


def uml_available() -> tuple[bool, str]:
    if shutil.which("linux.uml") is None:
        return False, "no linux.uml (apt-get install user-mode-linux)"
    if not UML_MODULES.is_dir() or not any(UML_MODULES.iterdir()):
        return False, f"no UML kernel modules under {UML_MODULES}"
    kver = uml_kernel_version()
    missing = [m for m in MODULES if not (UML_MODULES / kver / "kernel" / m).exists()]
    if missing:
        return False, f"UML kernel {kver} lacks modules {missing}"
    for tool in ("insmod", "ip"):
        if shutil.which(tool) is None and not Path(f"/usr/sbin/{tool}").exists() and not Path(f"/sbin/{tool}").exists():
            return False, f"no '{tool}' for the guest (apt-get install kmod iproute2)"
    return True, f"User-Mode Linux {kver}"


def uml_kernel_version() -> str:
    versions = sorted(p.name for p in UML_MODULES.iterdir() if p.is_dir())
    return versions[-1]


def build_shim(directory: Path) -> Path | None:
    """The ptrace xstate shim for AVX-512/AMX hosts; None without a C compiler (it is then not used)."""
    src = HERE / "uml_xstate_shim.c"
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None or not src.exists():
        return None
    out = directory / "uml_xstate_shim.so"
    r = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(out), str(src), "-ldl", "-lpthread"], capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        say(f"building the ptrace shim failed, booting without it: {r.stderr.strip()[:500]}")
        return None
    return out


def guest_script(work: Path, extra: list[str], command: list[str] | None = None) -> str:
    """The guest's init script: CAN modules, vcan0 up, then the vcan pytest run (or `command`)."""
    kver = uml_kernel_version()
    venv_bin = Path(sys.executable).parent
    env = {
        "PATH": f"{venv_bin}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "HOME": str(work / "home"),
        "LANG": "C.UTF-8",
        "PYTHONUNBUFFERED": "1",
        "HEXAPOSE_VCAN": "uml",
        "CI": os.environ.get("CI", ""),
        "TMPDIR": str(work / "tmp"),
    }
    # the tests' own settings (HEXAPOSE_RATE_HZ, ...) reach the guest; its init has none of the host's environment
    env.update({k: v for k, v in os.environ.items() if k.startswith("HEXAPOSE_") and k != "HEXAPOSE_VCAN"})
    exports = "\n".join(f"export {k}={shlex.quote(v)}" for k, v in env.items())
    insmods = "\n".join(
        f"insmod {UML_MODULES / kver / 'kernel' / m} || fail 'insmod {m}'" for m in MODULES
    )
    cmd = " ".join(shlex.quote(c) for c in (command or pytest_cmd(sys.executable, extra, work / "basetemp")))
    rc_file = work / "rc"
    return f"""#!/bin/sh
# hexapose vcan guest (generated by tests/harness/run_vcan.py); hostfs root = the host's /
{exports}
fail() {{ echo "{MARKER} setup failed: $1"; echo 97 > {shlex.quote(str(rc_file))}; sync; poweroff -f; }}
echo "{MARKER} started"
mount -t proc proc /proc || fail "mount proc"
mount -t sysfs sysfs /sys || fail "mount sysfs"
{insmods}
ip link add dev vcan0 type vcan || fail "ip link add vcan0"
ip link set up vcan0 || fail "ip link set up vcan0"
cd {shlex.quote(str(ROOT))} || fail "cd"
echo "{MARKER} vcan0 up, running: {cmd.replace('"', "'")}"
{cmd}
echo $? > {shlex.quote(str(rc_file))}
sync
echo "{MARKER} done"
poweroff -f
"""


def run_uml(extra: list[str], timeout: float, mem: str, command: list[str] | None = None) -> int:
    """Boot UML, run the vcan tests (or `command`, any command line for the guest) in it; its exit code."""
    work = Path(tempfile.mkdtemp(prefix="hexapose-vcan-uml-"))
    (work / "home").mkdir()
    (work / "tmp").mkdir()
    init = work / "init.sh"
    init.write_text(guest_script(work, extra, command))
    init.chmod(0o755)
    umid = f"hexapose-vcan-{os.getpid()}"
    cmd = ["linux.uml", f"mem={mem}", f"umid={umid}", "rootfstype=hostfs", "rootflags=/", "rw", "quiet",
           f"init={init}", "con=null", "con0=fd:0,fd:1"]
    env = dict(os.environ)
    shim = build_shim(work)
    if shim is not None:
        env["LD_PRELOAD"] = str(shim)
    say(f"booting User-Mode Linux {uml_kernel_version()} (timeout {timeout:.0f} s): " + " ".join(cmd))
    log_path = work / "console.log"
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True, env=env, cwd=work)
    started = threading.Event()

    def pump() -> None:
        assert proc.stdout is not None
        with log_path.open("wb") as log:
            for raw in iter(proc.stdout.readline, b""):
                log.write(raw)
                line = raw.decode("utf-8", "replace").rstrip("\r\n").replace("\r", "")
                if MARKER in line:
                    started.set()
                    say("guest: " + line.split(MARKER, 1)[1].strip())
                elif started.is_set():
                    print(line, flush=True)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    try:
        proc.wait(timeout=timeout)
        timed_out = False
    except subprocess.TimeoutExpired:
        timed_out = True
        os.killpg(proc.pid, 9)
        proc.wait()
    reader.join(10)
    wall = time.monotonic() - t0
    shutil.rmtree(Path.home() / ".uml" / umid, ignore_errors=True)
    rc_file = work / "rc"
    rc: int | None = None
    if rc_file.exists():
        try:
            rc = int(rc_file.read_text().strip())
        except ValueError:
            rc = None
    if timed_out or rc is None or not started.is_set():
        why = f"timed out after {timeout:.0f} s" if timed_out else ("the guest never started its init script" if not started.is_set() else "no exit code from the guest")
        say(f"UML run failed: {why} (UML exit {proc.returncode}); console tail ({log_path}):")
        tail = log_path.read_bytes().decode("utf-8", "replace").splitlines()[-40:] if log_path.exists() else []
        for line in tail:
            print("    " + line.rstrip("\r"), flush=True)
        return 1
    say(f"guest finished in {wall:.1f} s, pytest exit code {rc}")
    if rc == 97:
        return 1
    shutil.rmtree(work, ignore_errors=True)
    return rc


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("auto", "host", "uml"), default=os.environ.get("HEXAPOSE_VCAN_MODE", "auto"))
    ap.add_argument("--timeout", type=float, default=float(os.environ.get("HEXAPOSE_VCAN_TIMEOUT", "1200")), help="seconds (default 1200)")
    ap.add_argument("--mem", default="1G", help="UML guest memory (default 1G)")
    ap.add_argument("pytest_args", nargs="*", help="after --: passed to pytest (default: tests)")
    args = ap.parse_args(argv)

    reasons = []
    if args.mode in ("auto", "host"):
        ok, why = host_vcan()
        if ok:
            say(why)
            return _finish(run_host(args.pytest_args, args.timeout))
        reasons.append(why)
    if args.mode in ("auto", "uml"):
        ok, why = uml_available()
        if ok:
            say(f"{reasons[-1] if reasons else 'UML requested'}; using {why}")
            return _finish(run_uml(args.pytest_args, args.timeout, args.mem))
        reasons.append(why)
    msg = "vcan tests SKIPPED: " + "; ".join(reasons)
    if in_ci():
        say(msg + " -- and CI=true, where skipping them is a failure")
        return 1
    say(msg)
    return 0


def _finish(rc: int) -> int:
    if rc == 5:
        say("pytest collected no vcan tests")
        return 1
    return rc


if __name__ == "__main__":
    sys.exit(main())
