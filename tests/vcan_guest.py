"""A Linux guest with vcan for the socketcan tests, on kernels that have no vcan module.

The guest is Debian's kernel under qemu with the host's whole root shared read-write over 9p, so it runs the
same Python, packages and checkout at the same paths. `run_in_guest` builds a small initramfs with the 9p
modules once (into `cache_dir()`), boots the guest (KVM if it comes up, TCG otherwise), loads vcan, can_raw
and can_bcm, creates vcan0, runs a command there and powers off. `run_pytest_in_guest` runs a pytest
selection that way and returns the per-test reports that the guest's pytest wrote on the shared disk.

From a shell::

    python3 -m tests.vcan_guest                                 # the socketcan tests, in a guest
    python3 -m tests.vcan_guest -- tests/sim/test_sim_hardware.py -k socketcan
    python3 -m tests.vcan_guest --shell 'candump -n 3 vcan0 & cansend vcan0 123#01; wait'

Needs (Debian): `apt-get install qemu-system-x86 linux-image-amd64 can-utils initramfs-tools`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.guest_kernels import guest_numba_env, warm_guest_kernels
from tests.guest_timing import (
    ENV_HOST_WORKLOAD,
    ENV_INSIDE,
    workload_seconds,
)
from tests.helpers import REPO_ROOT, checkout_pythonpath

ENV_REPORT = "STEWART_GUEST_REPORT"  # inside the guest: where the pytest plugin writes the per-test reports
ENV_DISABLE = "STEWART_SOCKETCAN_GUEST"  # "0": no guest (they skip without vcan0); "first": before the host's tests
INSTALL_HINT = ("apt-get install qemu-system-x86 linux-image-amd64 can-utils initramfs-tools "
                "(a guest kernel with vcan), or on a kernel with vcan: modprobe vcan && "
                "for c in vcan0 vcan1; do ip link add dev $c type vcan && ip link set up $c; done")
GUEST_MODULES = ("virtio_pci", "9p", "9pnet", "9pnet_virtio", "netfs")  # added to the initramfs
CAN_MODULES = ("vcan", "can_raw", "can_bcm")  # loaded in the guest from the shared /lib/modules
CHANNELS = ("vcan0", "vcan1")  # two buses: the socketcan campaign runs a rig split over both
BOOT_MARK = "stewart-guest: vcan0 up"
KVM_PROBE_S = 8.0  # a KVM guest boots in ~3 s; one without the mark by then is hung (nested virtualisation)
RUNS_KEPT = 5
# The guest's own temporary files, in its RAM; the host's /tmp stays shared (a checkout may live there).
GUEST_TMP = "/run/guest-tmp"
# No AVX under emulation: with TCG's AVX (`-cpu max`, qemu 7.2) `stewart calibrate` segfaults in numpy.
TCG_CPU = "Nehalem"


class GuestError(RuntimeError):
    """The guest could not be built or booted, or did not finish; says why."""


@dataclass
class Background:
    """How a guest runs beside other work: at this niceness (qemu yields the CPUs to the host's processes), and
    powered off early once `cancelled` is set."""

    nice: int = 0
    cancelled: threading.Event = field(default_factory=threading.Event)

    def nice_prefix(self) -> list[str]:
        """`nice -n N` before qemu's argv (its vCPU threads inherit it), or nothing."""
        program = shutil.which("nice")
        return [program, "-n", str(self.nice)] if self.nice and program else []


def cache_dir() -> Path:
    """Where the initramfs, the KVM verdict and the last runs live (`$XDG_CACHE_HOME/stewart-hil/guest`)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "stewart-hil" / "guest"


def missing_vcan(channels: tuple[str, ...] = CHANNELS) -> list[str]:
    """The channels of `channels` that no socketcan bus opens on here (all of them off Linux)."""
    try:
        import can
    except ImportError:
        return list(channels)
    missing = []
    for channel in channels:
        try:
            can.Bus(interface="socketcan", channel=channel).shutdown()
        except Exception:  # python-can raises CanError subclasses, OSError, or ImportError off Linux
            missing.append(channel)
    return missing


@dataclass
class GuestTools:
    """The host programs and guest kernel files the guest needs; `missing` says what is not there."""

    qemu: str | None
    kernel: Path | None
    version: str | None
    mkinitramfs: str | None
    missing: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Everything is there."""
        return not self.missing


def find_tools() -> GuestTools:
    """Look for qemu, a /boot/vmlinuz-* whose /lib/modules has vcan, and mkinitramfs."""
    qemu = shutil.which("qemu-system-x86_64")
    mkinit = shutil.which("mkinitramfs") or next(
        (p for p in ("/usr/sbin/mkinitramfs", "/sbin/mkinitramfs") if os.access(p, os.X_OK)), None)
    kernel = version = None
    for image in sorted(Path("/boot").glob("vmlinuz-*"), reverse=True):
        candidate = image.name.removeprefix("vmlinuz-")
        if list((Path("/lib/modules") / candidate / "kernel/drivers/net/can").glob("vcan.ko*")):
            kernel, version = image, candidate
            break
    missing = []
    if qemu is None:
        missing.append("qemu-system-x86_64 (package qemu-system-x86)")
    if kernel is None:
        missing.append("a /boot/vmlinuz-* with vcan.ko in /lib/modules (package linux-image-amd64)")
    if mkinit is None and not (version and _initrd_path(version).exists()):
        missing.append("mkinitramfs (package initramfs-tools)")
    if not os.access("/boot", os.R_OK) or (kernel is not None and not os.access(kernel, os.R_OK)):
        missing.append("read access to /boot/vmlinuz-* (run as root)")
    return GuestTools(qemu, kernel, version, mkinit, missing)


def _initrd_path(version: str) -> Path:
    return cache_dir() / f"initrd-{version}-9p.img"


def build_initrd(tools: GuestTools) -> Path:
    """The initramfs with the 9p modules, built once per kernel version into the cache folder."""
    assert tools.version is not None
    target = _initrd_path(tools.version)
    if target.exists():
        return target
    if tools.mkinitramfs is None:
        raise GuestError(f"no mkinitramfs to build {target}; {INSTALL_HINT}")
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="stewart-initramfs-") as tmp:
        conf = Path(tmp) / "conf"
        shutil.copytree("/etc/initramfs-tools", conf, symlinks=True)
        text = (conf / "initramfs.conf").read_text()
        # only the listed modules (5 MB instead of 30 MB: quicker to build and to unpack under emulation)
        (conf / "initramfs.conf").write_text(
            "\n".join("MODULES=list" if line.startswith("MODULES=") else line for line in text.splitlines()) + "\n")
        with (conf / "modules").open("a") as modules:
            modules.write("\n" + "\n".join(GUEST_MODULES) + "\n")
        partial = target.with_suffix(f".{os.getpid()}.tmp")
        done = subprocess.run([tools.mkinitramfs, "-d", str(conf), "-o", str(partial), tools.version],
                              capture_output=True, text=True)
        if done.returncode != 0:
            partial.unlink(missing_ok=True)
            raise GuestError(f"mkinitramfs failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
        partial.replace(target)
    return target


_INIT = """#!/bin/sh
# The guest's init (written by tests/vcan_guest.py): mounts, vcan0 and vcan1, the command, power off.
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
grep -q ' /dev ' /proc/mounts || mount -t devtmpfs devtmpfs /dev
mkdir -p /dev/pts /dev/shm
mount -t devpts -o newinstance,ptmxmode=0666 devpts /dev/pts && ln -sf pts/ptmx /dev/ptmx
mount -t tmpfs shm /dev/shm
grep -q ' /run ' /proc/mounts || mount -t tmpfs run /run
mkdir -p {tmp} && mount -t tmpfs -o size=1g guest-tmp {tmp}
ip link set lo up
for m in {modules}; do modprobe $m || echo "modprobe $m failed"; done
ip link add dev vcan0 type vcan && ip link set up vcan0 && ip link add dev vcan1 type vcan && ip link set up vcan1 \
    && echo "{mark} $(cut -d' ' -f1 /proc/uptime)"
cd {cwd}
{env} {command} > {log} 2>&1
echo $? > {status}
sync
echo o > /proc/sysrq-trigger
sleep 60
"""


@dataclass
class GuestRun:
    """What one guest did."""

    returncode: int
    accel: str
    boot_s: float  # qemu start -> vcan0 up
    total_s: float  # qemu start -> power off
    folder: Path  # the run's files: init.sh, console.log, command.log, status
    console: str

    @property
    def log(self) -> str:
        """The command's output."""
        path = self.folder / "command.log"
        return path.read_text(errors="replace") if path.exists() else ""


def _kvm_verdict_path() -> Path:
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        boot = "unknown"
    return cache_dir() / f"kvm-{boot}"


def _accelerators() -> list[str]:
    """KVM first where it is usable and not known to hang on this boot of the host, then TCG."""
    verdict = _kvm_verdict_path()
    if os.access("/dev/kvm", os.R_OK | os.W_OK) and (not verdict.exists() or verdict.read_text() == "ok"):
        return ["kvm", "tcg"]
    return ["tcg"]


def _new_run_folder() -> Path:
    runs = cache_dir() / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    for old in sorted(runs.iterdir(), key=lambda p: p.stat().st_mtime)[:-RUNS_KEPT]:
        if time.time() - old.stat().st_mtime > 3 * 3600:  # another session's guest may still be running
            shutil.rmtree(old, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=time.strftime("%Y%m%d-%H%M%S-"), dir=runs))


def run_in_guest(command: list[str], env: dict[str, str] | None = None, cwd: Path = REPO_ROOT,
                 timeout_s: float = 1200.0, memory_mb: int = 3072, cpus: int = 2,
                 background: Background | None = None) -> GuestRun:
    """Boot the guest, run `command` (argv) in `cwd` with `env` on top of a minimal one, power off.

    Raises GuestError when the tools are missing, the guest does not boot, the command runs out of time or
    `background` is cancelled.
    """
    tools = find_tools()
    if not tools.ok:
        raise GuestError("cannot boot the socketcan guest: missing " + "; ".join(tools.missing) + f". {INSTALL_HINT}")
    initrd = build_initrd(tools)
    folder = _new_run_folder()
    base = {"HOME": os.environ.get("HOME", "/root"), "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
            "LANG": "C.UTF-8", "TERM": "dumb", ENV_INSIDE: "1", "TMPDIR": GUEST_TMP}
    full_env = {**base, **(env or {})}
    init = folder / "init.sh"
    init.write_text(_INIT.format(
        modules=" ".join(CAN_MODULES), mark=BOOT_MARK, tmp=GUEST_TMP, cwd=shlex.quote(str(cwd)),
        env="env -i " + " ".join(shlex.quote(f"{k}={v}") for k, v in full_env.items()),
        command=" ".join(shlex.quote(c) for c in command), log=shlex.quote(str(folder / "command.log")),
        status=shlex.quote(str(folder / "status"))))
    init.chmod(0o755)
    errors = []
    for accel in _accelerators():
        try:
            return _boot(tools, initrd, folder, accel, timeout_s, memory_mb, cpus, background or Background())
        except GuestError as exc:
            errors.append(f"{accel}: {exc}")
    raise GuestError("; ".join(errors) + f" (files in {folder})")


def _boot(tools: GuestTools, initrd: Path, folder: Path, accel: str, timeout_s: float, memory_mb: int,
          cpus: int, background: Background) -> GuestRun:
    assert tools.qemu is not None and tools.kernel is not None
    (folder / "status").unlink(missing_ok=True)
    cmdline = ("root=hostroot rootfstype=9p rootflags=trans=virtio,version=9p2000.L,msize=512000,cache=loose rw "
               f"init={folder / 'init.sh'} console=ttyS0 quiet loglevel=1 panic=-1")
    cpu = ["-accel", "kvm", "-cpu", "host"] if accel == "kvm" else ["-accel", "tcg,thread=multi", "-cpu", TCG_CPU]
    argv = [*background.nice_prefix(), tools.qemu, *cpu, "-m", str(memory_mb), "-smp", str(cpus), "-kernel", str(tools.kernel),
            "-initrd", str(initrd), "-append", cmdline,
            "-fsdev", "local,id=root9p,path=/,security_model=passthrough,multidevs=remap",
            "-device", "virtio-9p-pci,fsdev=root9p,mount_tag=hostroot",
            "-nographic", "-no-reboot", "-nodefaults", "-serial", "stdio", "-net", "none"]
    console_path = folder / f"console-{accel}.log"
    start = time.monotonic()
    boot_s = None
    with console_path.open("w+b") as console:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=console, stderr=subprocess.STDOUT)
        try:
            while proc.poll() is None:
                elapsed = time.monotonic() - start
                if boot_s is None:
                    console.seek(0)
                    if BOOT_MARK.encode() in console.read():
                        boot_s = elapsed
                        if accel == "kvm":
                            _kvm_verdict_path().write_text("ok")
                    elif accel == "kvm" and elapsed > KVM_PROBE_S:
                        _kvm_verdict_path().write_text("hangs")
                        raise GuestError(f"no boot under KVM within {KVM_PROBE_S:.0f} s (nested virtualisation?)")
                if elapsed > timeout_s:
                    raise GuestError(f"the guest did not finish within {timeout_s:.0f} s")
                if background.cancelled.wait(0.2):
                    raise GuestError("cancelled: the test session ended before the guest's tests did")
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
        console.seek(0)
        text = console.read().decode(errors="replace")
    total = time.monotonic() - start
    status = folder / "status"
    if boot_s is None:
        raise GuestError(f"the guest stopped before vcan0 was up (qemu exit {proc.returncode}); console:\n"
                         + text[-3000:])
    if not status.exists():
        raise GuestError(f"the command did not finish in the guest (qemu exit {proc.returncode}); console:\n"
                         + text[-3000:])
    return GuestRun(int(status.read_text().strip() or "255"), accel, boot_s, total, folder, text)


@dataclass
class PytestRun:
    """A pytest selection run in the guest: its exit code, per-test reports, and the figures."""

    guest: GuestRun
    reports: dict[str, list[dict[str, Any]]]  # nodeid -> the guest's setup/call/teardown reports
    factor: float
    tests_s: float


def run_pytest_in_guest(args: list[str], timeout_s: float = 1500.0, host_workload: float | None = None,
                        background: Background | None = None) -> PytestRun:
    """Run `python -m pytest ARGS` in the guest on this checkout; the guest plugin writes a JSON report.

    `host_workload` is `workload_seconds()` of this host unloaded (measured here when not given): the guest's
    timing factor is its own time for the workload over this."""
    if host_workload is None:
        host_workload = workload_seconds()
    warm_guest_kernels(cache_dir())
    report_path = None
    folder_env: dict[str, str] = {}
    report_dir = cache_dir() / "reports"
    report_dir.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(suffix=".json", dir=report_dir)
    os.close(fd)
    report_path = Path(name)
    folder_env = {
        # the checkout under test, whichever clone the editable install points at
        "PYTHONPATH": checkout_pythonpath(),
        ENV_REPORT: str(report_path), ENV_HOST_WORKLOAD: f"{host_workload:.6f}",
        # compiled kernels for the guest kept apart from the host's, and kept between runs
        **guest_numba_env(cache_dir()),
        "PYTHONUNBUFFERED": "1",
    }
    # without the plugins no socketcan test uses: each import costs the emulated guest seconds
    argv = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-p", "no:hypothesispytest", "-p", "no:benchmark",
            "-p", "tests.socketcan_plugin", "-rA", *args]
    try:
        guest = run_in_guest(argv, folder_env, timeout_s=timeout_s, background=background)
        try:
            data = json.loads(report_path.read_text() or "{}")
        except (OSError, json.JSONDecodeError) as exc:
            raise GuestError(f"pytest in the guest wrote no report ({exc}; exit {guest.returncode}):\n"
                             + guest.log[-3000:]) from exc
    finally:
        report_path.unlink(missing_ok=True)
    reports: dict[str, list[dict[str, Any]]] = {}
    for entry in data.get("reports", []):
        reports.setdefault(entry["nodeid"], []).append(entry)
    return PytestRun(guest, reports, float(data.get("factor", 1.0)), float(data.get("tests_s", 0.0)))


def main(argv: list[str] | None = None) -> int:
    """`python3 -m tests.vcan_guest [--shell CMD] [-- PYTEST ARGS]`: run in the guest, print the outcome."""
    parser = argparse.ArgumentParser(prog="python3 -m tests.vcan_guest", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shell", help="run this shell command in the guest instead of pytest")
    parser.add_argument("--timeout", type=float, default=1500.0, help="seconds for the whole guest run")
    parser.add_argument("pytest_args", nargs="*", help="pytest arguments (default: -k socketcan)")
    args = parser.parse_args(argv)
    try:
        if args.shell:
            env = {"PYTHONPATH": str(REPO_ROOT), **guest_numba_env(cache_dir())}
            guest = run_in_guest(["/bin/sh", "-c", args.shell], env, timeout_s=args.timeout)
            sys.stdout.write(guest.log)
            print(f"[guest: {guest.accel}, vcan0 up after {guest.boot_s:.1f} s, {guest.total_s:.1f} s in all, "
                  f"exit {guest.returncode}; files in {guest.folder}]")
            return guest.returncode
        run = run_pytest_in_guest(args.pytest_args or ["-k", "socketcan"], timeout_s=args.timeout)
    except GuestError as exc:
        print(f"guest: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(run.guest.log)
    print(f"[guest: {run.guest.accel}, vcan0 up after {run.guest.boot_s:.1f} s, tests {run.tests_s:.1f} s, "
          f"{run.guest.total_s:.1f} s in all, timing factor {run.factor:.1f}, exit {run.guest.returncode}]")
    return run.guest.returncode


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
