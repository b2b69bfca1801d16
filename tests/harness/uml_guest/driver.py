#!/usr/bin/python3
"""Boot-test driver, run inside the UML guest by hexapose-boottest.service (guest python3, stdlib only).

Exercises the installed hexapose.service under systemd as PID 1 and writes
everything it measured to /boottest/out/result.json; the host test
(tests/test_uml_systemd.py) makes the assertions.  Times are seconds on the
guest's monotonic clock.  Steps: vcan0 up (networkd), simulator started,
`systemctl start hexapose` (READY), sandbox facts of the main process, status
socket, SIGSTOP -> watchdog restart, SIGKILL -> Restart=, SIGHUP -> new MCAP
file, `systemctl stop` -> clean exit and a readable MCAP.
"""

from __future__ import annotations

import glob
import json
import os
import signal
import subprocess
import sys
import time
import traceback

OUT = "/boottest/out"
MODE = open("/boottest/mode").read().strip()  # "real" or "standin"
VENV = "/opt/hexapose/venv"
UNIT = "hexapose.service"
LOGS = "/var/log/private/hexapose"  # LogsDirectory= with DynamicUser=yes
RATE_HZ = open("/boottest/rate_hz").read().strip()  # the guest's loop rate, set by the harness
SIM_CMD = [f"{VENV}/bin/hexapose", "sim", "--interface", "socketcan", "--channel", "vcan0", "--rate", RATE_HZ]
R: dict = {"mode": MODE, "errors": [], "ok": False}


def now() -> float:
    return time.monotonic()


def save() -> None:
    tmp = f"{OUT}/result.json.tmp"
    with open(tmp, "w") as fh:
        json.dump(R, fh, indent=2, sort_keys=True)
    os.replace(tmp, f"{OUT}/result.json")


def sh(*cmd: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def show(*props: str) -> dict:
    out = sh("systemctl", "show", UNIT, "-p", ",".join(props)).stdout
    return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)


def wait_for(pred, timeout: float, interval: float = 0.02):
    """Poll pred() until truthy; (value, seconds waited) or (None, timeout)."""
    t0 = now()
    while now() - t0 < timeout:
        value = pred()
        if value:
            return value, now() - t0
        time.sleep(interval)
    return None, timeout


def proc_status(pid: int) -> dict:
    try:
        with open(f"/proc/{pid}/status") as fh:
            return dict(line.rstrip("\n").split(":\t", 1) for line in fh if ":\t" in line)
    except OSError:
        return {}


def main_pid() -> int:
    return int(show("MainPID").get("MainPID", "0") or 0)


def active_with_new_pid(old: int):
    s = show("ActiveState", "SubState", "MainPID")
    pid = int(s.get("MainPID", "0") or 0)
    return pid if s.get("ActiveState") == "active" and pid not in (0, old) else None


def step_interface() -> None:
    def up():
        r = sh("ip", "-j", "link", "show", "vcan0")
        if r.returncode != 0:
            return None
        link = json.loads(r.stdout)[0]
        return link if "UP" in link.get("flags", []) else None

    link, waited = wait_for(up, 60, 0.1)
    R["vcan0"] = {"up": bool(link), "waited_s": waited, "link": link}
    R["vcan0_device_unit"] = sh("systemctl", "show", "sys-subsystem-net-devices-vcan0.device", "-p", "ActiveState").stdout.strip()
    R["networkd_journal"] = sh("journalctl", "-b", "-u", "systemd-networkd", "--no-pager", "-o", "cat").stdout.splitlines()[-60:]


SIM: subprocess.Popen | None = None


def step_boot() -> None:
    """hexapose.service came up during boot (enabled), after vcan0 appeared, before any sensor data."""
    dev = "sys-subsystem-net-devices-vcan0.device"
    d = dict(l.split("=", 1) for l in sh("systemctl", "show", dev, "-p", "ActiveEnterTimestampMonotonic").stdout.splitlines() if "=" in l)
    u = show("ActiveState", "UnitFileState", "InactiveExitTimestampMonotonic", "ActiveEnterTimestampMonotonic", "ExecMainStartTimestampMonotonic", "StatusText", "NRestarts")
    R["boot"] = {
        "unit": u,
        "device_active_us": int(d.get("ActiveEnterTimestampMonotonic", "0") or 0),
        "service_starting_us": int(u.get("InactiveExitTimestampMonotonic", "0") or 0),
        "service_ready_us": int(u.get("ActiveEnterTimestampMonotonic", "0") or 0),
        "wanted_by": sh("systemctl", "show", UNIT, "-p", "WantedBy", "--value").stdout.strip(),
    }


def start_sim() -> subprocess.Popen | None:
    global SIM
    if MODE != "real":
        return None
    log = open(f"{OUT}/sim.log", "w")
    sim = SIM = subprocess.Popen(SIM_CMD, stdout=log, stderr=subprocess.STDOUT)
    time.sleep(1.0)
    R["sim"] = {"cmd": SIM_CMD, "running": sim.poll() is None, "returncode": sim.poll()}
    return sim


def step_start() -> None:
    t0 = now()
    r = sh("systemctl", "start", UNIT, timeout=120)
    R["start"] = {
        "returncode": r.returncode,
        "stderr": r.stderr,
        "seconds": now() - t0,
        "show": show("ActiveState", "SubState", "MainPID", "StatusText", "NRestarts", "Result", "WatchdogUSec", "Type"),
        "is_active": sh("systemctl", "is-active", UNIT).stdout.strip(),
    }
    # READY=1: a Type=notify unit turns active only when it arrived; the journal says "Started".
    ts = show("ExecMainStartTimestampMonotonic", "ActiveEnterTimestampMonotonic")
    R["start"]["ready_after_exec_s"] = (int(ts["ActiveEnterTimestampMonotonic"]) - int(ts["ExecMainStartTimestampMonotonic"])) / 1e6
    # WATCHDOG=1: the last keep-alive's timestamp moves while the loop runs.
    # (the daemon pings every WatchdogSec/2, so look for up to one WatchdogSec)
    w1 = int(show("WatchdogTimestampMonotonic")["WatchdogTimestampMonotonic"] or 0)
    w2, waited = wait_for(lambda: (w := int(show("WatchdogTimestampMonotonic")["WatchdogTimestampMonotonic"] or 0)) > w1 and w, 3.0, 0.05)
    R["start"]["watchdog_timestamps"] = [w1, w2 or w1]
    R["start"]["watchdog_advanced_after_s"] = waited


def step_sandbox() -> None:
    pid = main_pid()
    st = proc_status(pid)
    keys = ("Uid", "Gid", "CapEff", "CapBnd", "CapPrm", "NoNewPrivs", "Seccomp", "Seccomp_filters")
    R["sandbox"] = {k: st.get(k) for k in keys}
    R["sandbox"]["pid"] = pid
    R["sandbox"]["show"] = show("MemoryDenyWriteExecute", "ProtectSystem", "PrivateUsers", "DynamicUser", "RestrictAddressFamilies", "SystemCallFilter")
    R["sandbox"]["show"].pop("SystemCallFilter", None)  # long; its effect is the Seccomp line
    try:
        R["sandbox"]["sched_policy"] = os.sched_getscheduler(pid)
    except OSError as exc:
        R["sandbox"]["sched_policy"] = str(exc)
    dirs = {}
    for d in ("/run/hexapose", "/var/lib/hexapose", "/var/log/hexapose", "/etc/hexapose"):
        try:
            s = os.stat(d)
            dirs[d] = {"mode": oct(s.st_mode & 0o7777), "uid": s.st_uid, "islink": os.path.islink(d)}
        except OSError as exc:
            dirs[d] = str(exc)
    R["sandbox"]["dirs"] = dirs
    R["sandbox"]["run_listing"] = sorted(os.listdir("/run/hexapose")) if os.path.isdir("/run/hexapose") else None


def step_status() -> None:
    if MODE != "real":
        return

    def valid():
        r = sh(f"{VENV}/bin/hexapose", "status", "--json", timeout=20)
        return r if r.returncode == 0 else None

    r, waited = wait_for(valid, 60, 0.5)  # up to 17 s seen on a loaded machine
    last = r or sh(f"{VENV}/bin/hexapose", "status", "--json", timeout=20)
    try:
        doc = json.loads(last.stdout)
    except ValueError:
        doc = None
    R["status"] = {"returncode": last.returncode, "waited_s": waited, "json": doc, "stderr": last.stderr[-2000:]}
    # Anyone outside root and group hexapose is kept out (socket 0660 in a 0750 directory).
    other = sh("setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", f"{VENV}/bin/hexapose", "status", "--json", timeout=30)
    R["status"]["as_nobody"] = {"returncode": other.returncode, "stderr": other.stderr[-500:], "stdout": other.stdout[-200:]}
    socks = glob.glob("/run/hexapose/*.sock")
    R["status"]["socket_modes"] = {s: oct(os.stat(s).st_mode & 0o777) for s in socks}


def step_watchdog() -> None:
    before = show("MainPID", "NRestarts", "WatchdogUSec")
    pid = int(before["MainPID"])
    last_ping = int(show("WatchdogTimestampMonotonic")["WatchdogTimestampMonotonic"] or 0)
    os.kill(pid, signal.SIGSTOP)
    t0 = now()
    stopped_at = time.clock_gettime(time.CLOCK_MONOTONIC)
    seen: dict = {}
    deadline = t0 + 60
    while now() < deadline:
        s = show("ActiveState", "SubState", "MainPID", "Result", "NRestarts")
        t = now() - t0
        st = proc_status(pid)
        if "dead" not in seen and (not st or st.get("State", "").startswith("Z")):
            seen["dead"] = t
        if "result" not in seen and s.get("Result") == "watchdog":
            seen["result"] = t
        new = int(s.get("MainPID", "0") or 0)
        if "new_pid" not in seen and new not in (0, pid):
            seen["new_pid"] = t
        if "active" not in seen and new not in (0, pid) and s.get("ActiveState") == "active":
            seen["active"] = t
            break
        time.sleep(0.02)
    R["watchdog"] = {
        "old_pid": pid,
        "before": before,
        "after": show("MainPID", "NRestarts", "Result", "ActiveState"),
        "stop_to": seen,
        "since_last_ping_at_stop_s": (stopped_at * 1e6 - last_ping) / 1e6 if last_ping else None,
        "journal": [l for l in sh("journalctl", "-b", "-u", UNIT, "--no-pager", "-o", "cat").stdout.splitlines() if "atchdog" in l or "SIGABRT" in l or "Aborted" in l][-10:],
    }
    if proc_status(pid):
        os.kill(pid, signal.SIGCONT)  # never leave a stopped process behind


def step_kill9() -> None:
    before = show("MainPID", "NRestarts")
    pid = int(before["MainPID"])
    os.kill(pid, signal.SIGKILL)
    t0 = now()
    seen = {}
    while now() - t0 < 60:
        s = show("ActiveState", "MainPID", "Result")
        new = int(s.get("MainPID", "0") or 0)
        if "new_pid" not in seen and new not in (0, pid):
            seen["new_pid"] = now() - t0
        if new not in (0, pid) and s.get("ActiveState") == "active":
            seen["active"] = now() - t0
            break
        time.sleep(0.02)
    R["kill9"] = {"old_pid": pid, "before": before, "after": show("MainPID", "NRestarts", "Result", "ActiveState"), "kill_to": seen}


def mcap_files() -> list[str]:
    return sorted(glob.glob(f"{LOGS}/**/*.mcap", recursive=True), key=os.path.getmtime)


def step_reload() -> None:
    if MODE != "real":
        return
    wait_for(mcap_files, 10, 0.2)
    before = mcap_files()
    pid = main_pid()
    r = sh("systemctl", "reload", UNIT)
    files, waited = wait_for(lambda: (f := mcap_files()) and len(f) > len(before) and f, 10, 0.1)
    R["reload"] = {"returncode": r.returncode, "before": before, "after": mcap_files(), "waited_s": waited, "same_pid": main_pid() == pid}


def step_stop() -> None:
    pid = main_pid()
    t0 = now()
    r = sh("systemctl", "stop", UNIT, timeout=60)
    R["stop"] = {
        "returncode": r.returncode,
        "seconds": now() - t0,
        "pid": pid,
        "show": show("ActiveState", "Result", "ExecMainCode", "ExecMainStatus", "NRestarts"),
        "journal_tail": sh("journalctl", "-b", "-u", UNIT, "--no-pager", "-o", "short-monotonic").stdout.splitlines()[-40:],
    }


def step_mcap() -> None:
    if MODE != "real":
        return
    files = mcap_files()
    R["mcap"] = {"files": [(f, os.path.getsize(f)) for f in files]}
    if not files:
        return
    newest = files[-1]
    R["mcap"]["replay_available"] = sh(f"{VENV}/bin/hexapose", "replay", "--help").returncode == 0
    info = sh(f"{VENV}/bin/hexapose", "replay", "info", newest, timeout=60)
    R["mcap"]["replay_info"] = {"returncode": info.returncode, "stdout": info.stdout[-4000:], "stderr": info.stderr[-2000:]}
    code = (
        "import json,sys\n"
        "from mcap.reader import make_reader\n"
        "with open(sys.argv[1],'rb') as f:\n"
        "  r=make_reader(f); s=r.get_summary()\n"
        "  topics={c.id:c.topic for c in s.channels.values()} if s else {}\n"
        "  counts={}\n"
        "  for _,ch,_ in r.iter_messages(): counts[ch.topic]=counts.get(ch.topic,0)+1\n"
        "print(json.dumps({'summary': s is not None, 'stats': s.statistics.message_count if s and s.statistics else None,"
        " 'topics': counts}))\n"
    )
    rd = sh(f"{VENV}/bin/python", "-c", code, newest, timeout=120)
    R["mcap"]["reader"] = {"returncode": rd.returncode, "stderr": rd.stderr[-2000:]}
    if rd.returncode == 0:
        R["mcap"]["reader"].update(json.loads(rd.stdout))


def step_realtime() -> None:
    """The README's optional real-time drop-in: SCHED_FIFO 50 on every thread, sandbox unchanged."""
    src = "/usr/src/hexapose/systemd/hexapose.service.d/50-realtime.conf.example"
    dst = "/etc/systemd/system/hexapose.service.d/50-realtime.conf"
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    with open(src) as fi, open(dst, "w") as fo:
        fo.write(fi.read())
    sh("systemctl", "daemon-reload")
    try:
        r = sh("systemctl", "start", UNIT, timeout=120)
        pid = main_pid()
        threads = {}
        for tid in sorted(os.listdir(f"/proc/{pid}/task")) if pid else []:
            try:
                threads[tid] = [os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority]
            except OSError as exc:
                threads[tid] = str(exc)
        status = None
        if MODE == "real":  # a valid pose again, now computed by a SCHED_FIFO loop
            status, _ = wait_for(lambda: (x := sh(f"{VENV}/bin/hexapose", "status", "--json", timeout=20)).returncode == 0 and x, 60, 0.5)
            status = status or sh(f"{VENV}/bin/hexapose", "status", "--json", timeout=20)
        R["realtime"] = {
            "start_returncode": r.returncode,
            "show": show("ActiveState", "CPUSchedulingPolicy", "CPUSchedulingPriority", "RestrictRealtime", "LimitMEMLOCK"),
            "threads": threads,
            "status_returncode": status.returncode if status else None,
            "status_summary": (json.loads(status.stdout).get("summary") if status and status.stdout.startswith("{") else None),
        }
        stop = sh("systemctl", "stop", UNIT, timeout=60)
        R["realtime"]["stop"] = {"returncode": stop.returncode, "show": show("ActiveState", "Result")}
    finally:
        os.unlink(dst)
        sh("systemctl", "daemon-reload")


def step_static_user() -> None:
    """README: with a static system user "hexapose", systemd uses it instead of a transient one,
    hands it the existing directories, and members of group hexapose can run `hexapose status`."""
    import grp
    import pwd

    r = sh("useradd", "--system", "--user-group", "--no-create-home", "--shell", "/usr/sbin/nologin", "hexapose")
    out: dict = {"useradd": r.returncode, "useradd_stderr": r.stderr[-300:]}
    R["static_user"] = out
    try:
        uid, gid = pwd.getpwnam("hexapose").pw_uid, grp.getgrnam("hexapose").gr_gid
        out.update(uid=uid, gid=gid)
        out["start"] = sh("systemctl", "start", UNIT, timeout=120).returncode
        st = proc_status(main_pid())
        out["main_uid"] = int(st["Uid"].split()[0]) if st else None
        member = ["setpriv", "--reuid=65534", "--regid=65534", f"--groups={gid}", f"{VENV}/bin/hexapose", "status", "--json"]
        ok, waited = wait_for(lambda: (x := sh(*member, timeout=30)).returncode == 0 and x, 60, 0.5)
        last = ok or sh(*member, timeout=30)
        out["as_member"] = {"returncode": last.returncode, "waited_s": waited, "stderr": last.stderr[-300:]}
        logs = [os.stat(f).st_uid for f in mcap_files()]
        out["log_owners"] = sorted(set(logs))
        out["stop"] = sh("systemctl", "stop", UNIT, timeout=60).returncode
    finally:
        out["userdel"] = sh("userdel", "hexapose").returncode  # the cached guest must stay as built


def main() -> None:
    R["uptime_at_driver_s"] = float(open("/proc/uptime").read().split()[0])
    R["systemd_version"] = sh("systemctl", "--version").stdout.splitlines()[0]
    import hashlib

    unit = sh("systemctl", "show", UNIT, "-p", "FragmentPath", "--value").stdout.strip()
    R["unit_path"] = unit
    R["unit_sha256"] = hashlib.sha256(open(unit, "rb").read()).hexdigest() if unit else None
    R["dropins"] = {}
    for path in sh("systemctl", "show", UNIT, "-p", "DropInPaths", "--value").stdout.split():
        R["dropins"][os.path.basename(path)] = open(path).read()
    save()
    sim = None
    try:
        for name, step in (
            ("interface", step_interface),
            ("boot", step_boot),
            ("sim", lambda: None),
            ("start", step_start),
            ("sandbox", step_sandbox),
            ("status", step_status),
            ("watchdog", step_watchdog),
            ("kill9", step_kill9),
            ("reload", step_reload),
            ("stop", step_stop),
            ("mcap", step_mcap),
            ("realtime", step_realtime),
            ("static_user", step_static_user),
        ):
            t0 = now()
            if name == "sim":
                sim = start_sim()
            else:
                step()
            R.setdefault("step_s", {})[name] = now() - t0
            save()
        R["ok"] = True
    except Exception:  # noqa: BLE001 - everything goes to the result file for the host to report
        R["errors"].append(traceback.format_exc())
    finally:
        if sim is not None and sim.poll() is None:
            sim.terminate()
            try:
                sim.wait(10)
            except subprocess.TimeoutExpired:
                sim.kill()
        try:
            R["sim_log_tail"] = open(f"{OUT}/sim.log").read()[-3000:]
        except OSError:
            pass
        R["unit_journal"] = sh("journalctl", "-b", "-u", UNIT, "--no-pager", "-o", "short-monotonic").stdout.splitlines()[-150:]
        R["failed_units"] = sh("systemctl", "--failed", "--no-legend", "--plain").stdout.splitlines()
        save()
        print("boottest driver done: ok=%s" % R["ok"], flush=True)


if __name__ == "__main__":
    main()
    sys.exit(0)
