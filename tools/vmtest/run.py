#!/usr/bin/env python3
"""Run pytest inside a small qemu VM whose kernel has SocketCAN and vcan0.

    python tools/vmtest/run.py [options] -- PYTEST_ARGS...

For machines whose kernel has no SocketCAN (see tools/vmtest/README.md). The
first run prepares, and caches in .cache/vm/, Debian's kernel package (the one
``apt-cache depends linux-image-amd64`` names) and a gzip'd cpio initramfs with
busybox-static, the virtio/9p/CAN modules and tools/vmtest/init.sh. Each run
boots that kernel under qemu (TCG, software emulation) with the host's ``/``
shared read-only over 9p and a fresh temporary directory shared writable for
the results. In the guest, init.sh creates vcan0, chroots into the host root,
times a short workload against the host's figures for it (calibrate.py: the
guest's speed is measured, not assumed) and runs ``<python> -m pytest
PYTEST_ARGS`` in the project checkout (the same absolute path as on the host)
with CANDIAG_VM=1, CANDIAG_TIME_SCALE (margin x the measured slowdown, at
least the floor) and CANDIAG_GUEST_FACTOR (the slowdown) set.
The pytest output is streamed here; the exit status is pytest's.

Exit status: pytest's own (0-5); 2 usage; 77 the VM cannot be had here (qemu,
busybox-static, kmod or the kernel package missing; one line says which and
how to get it); 124 timed out (qemu killed); 125 the VM failed before pytest
reported a status (the console log is printed); 130/143 interrupted.

Standard library only; every subprocess gets an argv list.
"""

from __future__ import annotations

import argparse
import fcntl
import gzip
import hashlib
import json
import lzma
import os
import re
import shlex
import shutil
import signal
import stat
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

EXIT_USAGE = 2
EXIT_UNAVAILABLE = 77
EXIT_TIMEOUT = 124
EXIT_VM_FAILED = 125

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
INIT_SCRIPT = HERE / "init.sh"
DEFAULT_CACHE = ROOT / ".cache" / "vm"
CALIBRATE = HERE / "calibrate.py"
DEFAULT_TIMEOUT = 900.0
META_PACKAGE = "linux-image-amd64"

#: Modules the guest loads (dependencies are resolved with modinfo and loaded
#: first), and ones added when the kernel package has them.
MODULES = ["virtio_ring", "virtio", "virtio_pci_modern_dev", "virtio_pci_legacy_dev", "virtio_pci",
           "netfs", "fscache", "9pnet", "9pnet_virtio", "9p",
           "can", "can-raw", "can-dev", "vcan"]
OPTIONAL_MODULES = ["can-bcm", "can-gw", "vxcan"]

ANSI_ESCAPE = re.compile(r"\x1b(\[[0-9;?]*[ -/]*[@-~]|[@-~])|\r")
START_MARK = "@@vmtest: job start@@"
END_MARK = "@@vmtest: job end@@"
PROG = "vmtest"


class Unavailable(Exception):
    """The VM cannot be had on this machine; the message says why and how to fix it."""


class Interrupted(Exception):
    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def log(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr, flush=True)


# -- preparing the cache ------------------------------------------------------------------


def _run(argv: list[str], **kw) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, check=False, **kw)


def kernel_package_name() -> str | None:
    """The exact linux-image-6.x-NN-amd64 name the meta package depends on, or None."""
    if shutil.which("apt-cache") is None:
        return None
    result = _run(["apt-cache", "depends", META_PACKAGE])
    if result.returncode != 0:
        return None
    for line in result.stdout.splitlines():
        m = re.match(r"\s*\|?Depends:\s*(linux-image-\d\S*)\s*$", line)
        if m:
            return m.group(1)
    return None


def is_static_elf(path: Path) -> bool:
    """True for an ELF executable without a program interpreter (PT_INTERP)."""
    with path.open("rb") as f:
        head = f.read(64)
        if head[:4] != b"\x7fELF" or head[4] != 2:  # ELFCLASS64
            return False
        endian = "<" if head[5] == 1 else ">"
        phoff, = struct.unpack_from(endian + "Q", head, 0x20)
        phentsize, phnum = struct.unpack_from(endian + "HH", head, 0x36)
        f.seek(phoff)
        table = f.read(phentsize * phnum)
    return all(struct.unpack_from(endian + "I", table, i * phentsize)[0] != 3
               for i in range(phnum))


def find_busybox() -> Path:
    for cand in (shutil.which("busybox"), "/bin/busybox", "/usr/bin/busybox"):
        if cand and Path(cand).is_file():
            path = Path(cand).resolve()
            if is_static_elf(path):
                return path
            raise Unavailable(f"{path} is dynamically linked and cannot run in the guest's "
                              "initramfs: install busybox-static (apt-get install busybox-static)")
    raise Unavailable("busybox not found: install busybox-static (apt-get install busybox-static)")


def find_qemu() -> str:
    qemu = shutil.which("qemu-system-x86_64")
    if qemu is None:
        raise Unavailable("qemu-system-x86_64 not found: install qemu-system-x86 "
                          "(apt-get install --no-install-recommends qemu-system-x86)")
    return qemu


def _mod_key(name: str) -> str:
    return name.replace("-", "_")


def _module_index(moddir: Path) -> dict[str, Path]:
    index = {}
    for path in moddir.rglob("*.ko*"):
        name = path.name
        for suffix in (".ko", ".ko.xz", ".ko.gz"):
            if name.endswith(suffix):
                index[_mod_key(name[: -len(suffix)])] = path
    return index


def _module_depends(path: Path) -> list[str]:
    result = _run(["modinfo", "-F", "depends", str(path)])
    if result.returncode != 0:
        raise RuntimeError(f"modinfo {path}: {result.stderr.strip()}")
    return [d for d in result.stdout.strip().split(",") if d]


def _resolve_modules(moddir: Path) -> list[tuple[str, Path]]:
    """(name, file) of the wanted modules and their dependencies, in load order."""
    index = _module_index(moddir)
    builtin_file = moddir / "modules.builtin"
    builtin = set()
    if builtin_file.exists():
        builtin = {_mod_key(Path(line).name.removesuffix(".ko"))
                   for line in builtin_file.read_text().split()}
    order: list[tuple[str, Path]] = []
    done: set[str] = set()

    def visit(name: str, stack: tuple[str, ...]) -> None:
        key = _mod_key(name)
        if key in done or key in builtin:
            return
        if key in stack:
            raise RuntimeError(f"module dependency cycle: {' -> '.join(stack + (key,))}")
        if key not in index:
            raise RuntimeError(f"module {name} is neither in the kernel package nor built in")
        for dep in _module_depends(index[key]):
            visit(dep, stack + (key,))
        done.add(key)
        order.append((index[key].name.split(".ko")[0], index[key]))

    for name in MODULES:
        visit(name, ())
    for name in OPTIONAL_MODULES:
        if _mod_key(name) in index or _mod_key(name) in builtin:
            visit(name, ())
    return order


def _read_module(path: Path) -> bytes:
    data = path.read_bytes()
    if path.name.endswith(".xz"):
        return lzma.decompress(data)
    if path.name.endswith(".gz"):
        return gzip.decompress(data)
    return data


def prepare_kernel(cache: Path, name: str) -> Path:
    """.cache/vm/<name>/ with vmlinuz and modules/ (+ load-order), made once."""
    kdir = cache / name
    stamp = kdir / "stamp.json"
    want = {"modules": MODULES, "optional": OPTIONAL_MODULES}
    if stamp.exists() and json.loads(stamp.read_text()).get("want") == want:
        return kdir
    debs = cache / "debs"
    debs.mkdir(parents=True, exist_ok=True)
    deb = next(iter(sorted(debs.glob(f"{name}_*.deb"))), None)
    if deb is None:
        if shutil.which("apt-get") is None:
            raise Unavailable(f"apt-get not found: cannot download the kernel package {name}")
        if shutil.which("dpkg") is None:
            raise Unavailable("dpkg not found: cannot unpack the kernel package")
        dl = Path(tempfile.mkdtemp(prefix="download-", dir=cache))
        try:
            os.chmod(dl, 0o755)  # apt's _apt sandbox user writes there
            log(f"downloading {name} (apt-get download, about 70 MB) ...")
            result = _run(["apt-get", "download", "-q", name], cwd=dl)
            got = sorted(dl.glob(f"{name}_*.deb"))
            if result.returncode != 0 or not got:
                why = (result.stderr.strip().splitlines() or ["no .deb appeared"])[-1]
                raise Unavailable(f"apt-get download {name} failed ({why}): run apt-get update "
                                  "and check that the Debian mirror is reachable")
            deb = debs / got[0].name
            shutil.move(str(got[0]), deb)
        finally:
            shutil.rmtree(dl, ignore_errors=True)
    if shutil.which("modinfo") is None:
        raise Unavailable("modinfo not found: install kmod (apt-get install kmod)")
    log(f"unpacking {deb.name} ...")
    unpack = Path(tempfile.mkdtemp(prefix="unpack-", dir=cache))
    try:
        result = _run(["dpkg", "-x", str(deb), str(unpack)])
        if result.returncode != 0:
            raise RuntimeError(f"dpkg -x {deb}: {result.stderr.strip()}")
        vmlinuz = sorted((unpack / "boot").glob("vmlinuz-*"))
        moddirs = sorted(p for p in (unpack / "lib" / "modules").glob("*") if p.is_dir())
        if len(vmlinuz) != 1 or len(moddirs) != 1:
            raise RuntimeError(f"{deb.name}: expected one boot/vmlinuz-* and one lib/modules/*")
        order = _resolve_modules(moddirs[0])
        new = Path(tempfile.mkdtemp(prefix=f"{name}-", dir=cache))
        os.chmod(new, 0o755)
        (new / "modules").mkdir()
        shutil.copy2(vmlinuz[0], new / "vmlinuz")
        for mod, path in order:
            (new / "modules" / f"{mod}.ko").write_bytes(_read_module(path))
        (new / "modules" / "load-order").write_text("".join(f"{m}\n" for m, _ in order))
        (new / "stamp.json").write_text(json.dumps(
            {"package": name, "deb": deb.name, "release": moddirs[0].name, "want": want,
             "load_order": [m for m, _ in order]}, indent=1) + "\n")
        if kdir.exists():
            shutil.rmtree(kdir)
        new.rename(kdir)
    finally:
        shutil.rmtree(unpack, ignore_errors=True)
    return kdir


class Cpio:
    """A writer of the newc cpio format (what the kernel unpacks as an initramfs)."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.ino = 1

    @staticmethod
    def _pad(n: int) -> bytes:
        return b"\0" * (-n % 4)

    def add(self, name: str, mode: int, data: bytes = b"", rdev: tuple[int, int] = (0, 0)) -> None:
        encoded = name.encode() + b"\0"
        fields = [self.ino, mode, 0, 0, 1, 0, len(data), 0, 0, rdev[0], rdev[1], len(encoded), 0]
        header = b"070701" + b"".join(b"%08X" % f for f in fields)
        self.parts += [header, encoded, self._pad(len(header) + len(encoded)), data,
                       self._pad(len(data))]
        self.ino += 1

    def dir(self, name: str) -> None:
        self.add(name, stat.S_IFDIR | 0o755)

    def file(self, name: str, data: bytes, perm: int = 0o644) -> None:
        self.add(name, stat.S_IFREG | perm, data)

    def symlink(self, name: str, target: str) -> None:
        self.add(name, stat.S_IFLNK | 0o777, target.encode())

    def chardev(self, name: str, major: int, minor: int) -> None:
        self.add(name, stat.S_IFCHR | 0o600, rdev=(major, minor))

    def finish(self) -> bytes:
        self.ino = 0
        self.add("TRAILER!!!", 0)
        return b"".join(self.parts)


def prepare_initramfs(kdir: Path, busybox: Path) -> Path:
    """kdir/initramfs-<hash>.cpio.gz from busybox, init.sh and the modules; made once."""
    moddir = kdir / "modules"
    order = (moddir / "load-order").read_text().split()
    inputs = [("bin/busybox", busybox.read_bytes(), 0o755),
              ("init", INIT_SCRIPT.read_bytes(), 0o755),
              ("lib/modules/load-order", (moddir / "load-order").read_bytes(), 0o644)]
    inputs += [(f"lib/modules/{m}.ko", (moddir / f"{m}.ko").read_bytes(), 0o644) for m in order]
    digest = hashlib.sha256()
    for name, data, perm in inputs:
        digest.update(f"{name}\0{perm}\0{len(data)}\0".encode())
        digest.update(data)
    out = kdir / f"initramfs-{digest.hexdigest()[:16]}.cpio.gz"
    if out.exists():
        return out
    cpio = Cpio()
    for d in ("bin", "dev", "etc", "lib", "lib/modules", "newroot", "proc", "results", "sys",
              "tmp"):
        cpio.dir(d)
    cpio.chardev("dev/console", 5, 1)
    cpio.chardev("dev/null", 1, 3)
    cpio.symlink("bin/sh", "busybox")
    for name, data, perm in inputs:
        cpio.file(name, data, perm)
    tmp = out.with_suffix(".tmp")
    tmp.write_bytes(gzip.compress(cpio.finish(), compresslevel=6, mtime=0))
    for old in kdir.glob("initramfs-*.cpio.gz"):
        old.unlink()
    tmp.rename(out)
    return out


def prepare(cache: Path) -> tuple[str, Path, Path, Path]:
    """(qemu, vmlinuz, initramfs, busybox); raises Unavailable with the reason."""
    qemu = find_qemu()
    busybox = find_busybox()
    cache.mkdir(parents=True, exist_ok=True)
    with (cache / ".lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # two runs at once prepare one after the other
        name = kernel_package_name()
        cached = sorted((p for p in cache.glob("linux-image-*") if (p / "stamp.json").exists()),
                        key=lambda p: p.stat().st_mtime)
        try:
            if name is None:
                raise Unavailable(f"`apt-cache depends {META_PACKAGE}` names no kernel package: "
                                  "run apt-get update (needs Debian's package lists)")
            kdir = prepare_kernel(cache, name)
            for old in cached:  # an older kernel, after a Debian point release
                if old != kdir:
                    shutil.rmtree(old, ignore_errors=True)
            for deb in (cache / "debs").glob("*.deb"):
                if not deb.name.startswith(f"{name}_"):
                    deb.unlink()
        except Unavailable as exc:
            if not cached:
                raise
            kdir = cached[-1]
            log(f"{exc}; using the cached {kdir.name}")
        initramfs = prepare_initramfs(kdir, busybox)
    return qemu, kdir / "vmlinuz", initramfs, busybox


# -- running ------------------------------------------------------------------------------


def _under(path: Path, top: str) -> bool:
    return path == Path(top) or Path(top) in path.parents


def write_job(results: Path, python: str, pytest_args: list[str], time_scale: float | None,
              extra_env: list[str], vcan: list[str], hostroot_cache: str,
              margin: float = 1.5, floor: float = 3.0) -> None:
    """job.sh for the guest: with ``time_scale`` None, it first measures the
    guest against the host's figures in results/host.json (calibrate.py) and
    runs pytest with the CANDIAG_TIME_SCALE and CANDIAG_GUEST_FACTOR it found."""
    real_python = Path(python).resolve()
    venv_prefix = Path(python).absolute().parent.parent
    tmpfs_tmp = not any(_under(p, "/tmp") for p in (ROOT, venv_prefix, real_python))
    env = {
        "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "HOME": "/root",
        "LANG": "C.UTF-8",
        "TERM": "dumb",
        "PYTHONUNBUFFERED": "1",
        "PYTHONDONTWRITEBYTECODE": "1",  # the host root is read-only in the guest
        "CANDIAG_VM": "1",
    }
    if not tmpfs_tmp:
        # /tmp stays the host's (the project or its Python lives there), so the
        # tests' temporary files go to the guest's own tmpfs on /dev/shm: not
        # the 9p results share, where a Unix socket (a special file) makes
        # qemu drop the share as a "broken or compromised client"
        env["TMPDIR"] = "/dev/shm"
    for item in extra_env:
        key, _, value = item.partition("=")
        env[key] = value
    argv = [python, "-m", "pytest", "-p", "no:cacheprovider", *pytest_args]
    env_i = "env -i " + " ".join(shlex.quote(f"{k}={v}") for k, v in env.items())
    job = ["#!/bin/sh", "# written by tools/vmtest/run.py; runs in the guest's chroot",
           f"cd {shlex.quote(str(ROOT))} || exit 125"]
    if time_scale is None:
        scale_env = results / "scale.env"
        calibrate = [python, str(CALIBRATE), "scale", "--reference", str(results / "host.json"),
                     "--margin", f"{margin:g}", "--floor", f"{floor:g}",
                     "--env-out", str(scale_env)]
        job += [f"{env_i} {shlex.join(calibrate)} || exit 125",
                f". {shlex.quote(str(scale_env))} || exit 125",
                f'exec {env_i} "CANDIAG_TIME_SCALE=$CANDIAG_TIME_SCALE" '
                f'"CANDIAG_GUEST_FACTOR=$CANDIAG_GUEST_FACTOR" {shlex.join(argv)}', ""]
    else:
        job += [f"exec {env_i} CANDIAG_TIME_SCALE={time_scale:g} {shlex.join(argv)}", ""]
    (results / "job.sh").write_text("\n".join(job))
    conf = {"VM_RESULTS": str(results), "VM_TMPFS_TMP": "1" if tmpfs_tmp else "0",
            "VM_VCAN": " ".join(vcan), "VM_HOSTROOT_CACHE": hostroot_cache}
    (results / "job.conf").write_text("".join(f"{k}={shlex.quote(v)}\n" for k, v in conf.items()))


def qemu_argv(qemu: str, vmlinuz: Path, initramfs: Path, results: Path, mem: int,
              smp: int) -> list[str]:
    return [qemu, "-accel", "tcg", "-m", str(mem), "-smp", str(smp), "-nographic",
            "-no-reboot", "-nic", "none",
            "-kernel", str(vmlinuz), "-initrd", str(initramfs),
            "-append", "console=ttyS0 quiet loglevel=3 panic=-1",
            "-virtfs", "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,"
                       "multidevs=remap",
            "-virtfs", f"local,path={results},mount_tag=results,security_model=none,"
                       "multidevs=remap"]


class Console(threading.Thread):
    """Reads qemu's serial console: prints the job's lines, keeps the rest for errors."""

    def __init__(self, stream, verbose: bool) -> None:
        super().__init__(daemon=True)
        self.stream = stream
        self.verbose = verbose
        self.boot_log: deque[str] = deque(maxlen=200)
        self.in_job = False
        self.job_started: float | None = None
        self.job_ended: float | None = None

    def run(self) -> None:
        for raw in iter(self.stream.readline, b""):
            line = ANSI_ESCAPE.sub("", raw.decode("utf-8", "replace").rstrip("\r\n"))
            if line.endswith(START_MARK):
                self.in_job, self.job_started = True, time.monotonic()
                continue
            if line.endswith(END_MARK):
                self.in_job, self.job_ended = False, time.monotonic()
                continue
            if self.in_job:
                print(line, flush=True)
            else:
                self.boot_log.append(line)
                if self.verbose:
                    print(f"[guest] {line}", file=sys.stderr, flush=True)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    for sig, wait in ((signal.SIGTERM, 5), (signal.SIGKILL, 5)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            pass


def run_vm(args: argparse.Namespace, pytest_args: list[str]) -> int:
    t0 = time.monotonic()
    try:
        qemu, vmlinuz, initramfs, _ = prepare(args.cache_dir)
    except Unavailable as exc:
        log(f"cannot run the VM here: {exc}"
            + ("; skipped (--skip-if-unavailable)" if args.skip_if_unavailable else ""))
        return 0 if args.skip_if_unavailable else EXIT_UNAVAILABLE
    except (RuntimeError, OSError) as exc:
        log(f"preparing the VM failed: {exc}")
        return EXIT_VM_FAILED
    t_prepared = time.monotonic()
    if args.verbose or t_prepared - t0 > 2:
        log(f"prepared in {t_prepared - t0:.1f} s ({vmlinuz.parent})")
    if args.prepare_only:
        return 0
    results = Path(tempfile.mkdtemp(prefix="candiag-vm-")).resolve()
    proc = None
    try:
        os.chmod(results, 0o755)
        if args.time_scale is None:
            host = measure_host(args.python, results / "host.json")
            if host is None:
                return EXIT_VM_FAILED
        write_job(results, args.python, pytest_args, args.time_scale, args.env, args.vcan,
                  args.hostroot_cache, args.scale_margin, args.scale_floor)
        argv = qemu_argv(qemu, vmlinuz, initramfs, results, args.mem, args.smp)
        if args.verbose:
            log("$ " + shlex.join(argv))
        t_boot = time.monotonic()
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, start_new_session=True)
        console = Console(proc.stdout, args.verbose)
        console.start()
        try:
            proc.wait(timeout=max(1.0, args.timeout - (t_boot - t0)))
        except subprocess.TimeoutExpired:
            stop(proc)
            console.join(timeout=5)
            print(flush=True)
            where = "in pytest" if console.job_started else "before pytest started"
            log(f"timed out after {args.timeout:g} s ({where}): qemu killed; raise --timeout, "
                "or look for a hanging test (-v shows the guest console)")
            _print_tail(console)
            return EXIT_TIMEOUT
        console.join(timeout=5)
        t_end = time.monotonic()
        status_file = results / "status"
        if not status_file.exists():
            err = results / "guest-error"
            why = err.read_text().strip() if err.exists() else f"qemu exited with {proc.returncode}"
            log(f"the VM failed before pytest reported a status: {why}")
            _print_tail(console)
            return EXIT_VM_FAILED
        status = int(status_file.read_text().strip() or EXIT_VM_FAILED)
        if console.job_started is not None:
            boot = console.job_started - t_boot
            job = (console.job_ended or t_end) - console.job_started
            scale = _scale_line(results / "scale.env", args.time_scale)
            log(f"pytest exit status {status}; {scale}; boot to pytest {boot:.1f} s, "
                f"pytest {job:.1f} s (calibration included), whole run {t_end - t0:.1f} s")
        return status
    finally:
        if proc is not None:
            stop(proc)
        shutil.rmtree(results, ignore_errors=True)


def _scale_line(scale_env: Path, fixed: float | None) -> str:
    if fixed is not None:
        return f"CANDIAG_TIME_SCALE={fixed:g} (given)"
    try:
        values = dict(line.split("=", 1) for line in scale_env.read_text().split())
        return (f"CANDIAG_TIME_SCALE={values['CANDIAG_TIME_SCALE']} (guest measured "
                f"{values['CANDIAG_GUEST_FACTOR']}x slower)")
    except (OSError, ValueError, KeyError):
        return "no measured scale"


def measure_host(python: str, out: Path) -> dict | None:
    """The host's figures for calibrate.py's workload (one copy, the best of
    three rounds: the host CPU's own speed), written to ``out``; None on failure."""
    t0 = time.monotonic()
    result = _run([python, str(CALIBRATE), "measure", "--repeat", "3"], stdin=subprocess.DEVNULL)
    if result.returncode != 0:
        log(f"measuring the host failed: {result.stderr.strip()[-500:]}")
        return None
    out.write_text(result.stdout)
    host = json.loads(result.stdout)
    log("host measured: " + ", ".join(f"{p} {host[p] * 1000:.0f} ms" for p in
                                      ("startup", "frames", "cpu"))
        + f" (frames on {host['interface']}; {time.monotonic() - t0:.1f} s)")
    return host


def _print_tail(console: Console) -> None:
    tail = list(console.boot_log)[-40:]
    if tail:
        print("---- last lines of the guest console ----", file=sys.stderr)
        print("\n".join(tail), file=sys.stderr, flush=True)


def default_python() -> str:
    if sys.prefix != sys.base_prefix:  # run with a virtualenv's python
        return sys.executable
    venv = ROOT / ".venv" / "bin" / "python"
    return str(venv) if venv.exists() else sys.executable


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    if "--" in argv:
        i = argv.index("--")
        own, pytest_args = argv[:i], argv[i + 1:]
    else:
        own, pytest_args = argv, []
    p = argparse.ArgumentParser(
        prog="tools/vmtest/run.py", description=__doc__.split("\n\n")[0],
        usage="%(prog)s [options] -- PYTEST_ARGS...",
        epilog="Exit status: pytest's; 77 VM unavailable here; 124 timeout; 125 VM failure.")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT,
                   help="seconds for the whole run, preparing included (default %(default)g)")
    p.add_argument("--time-scale", type=float, default=None,
                   help="CANDIAG_TIME_SCALE in the guest (default: measured at boot by "
                        "calibrate.py against the host)")
    p.add_argument("--scale-margin", type=float, default=1.5,
                   help="the measured scale is margin x the guest's slowdown (default %(default)g)")
    p.add_argument("--scale-floor", type=float, default=3.0,
                   help="the least measured scale (default %(default)g)")
    p.add_argument("--python", default=default_python(),
                   help="the interpreter that runs pytest in the guest (default %(default)s)")
    p.add_argument("--env", action="append", default=[], metavar="NAME=VALUE",
                   help="extra environment for pytest in the guest (repeatable)")
    p.add_argument("--vcan", action="append", default=None, metavar="NAME",
                   help="vcan interfaces the guest creates (default vcan0; repeatable)")
    p.add_argument("--mem", type=int, default=2048, help="guest memory in MiB (default 2048)")
    p.add_argument("--smp", type=int, default=2, help="guest CPUs (default 2)")
    p.add_argument("--hostroot-cache", default="cache=loose",
                   help="9p cache option for the read-only host root (default %(default)s)")
    p.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE,
                   help="where the kernel and initramfs are kept (default .cache/vm)")
    p.add_argument("--prepare-only", action="store_true",
                   help="build the cache and exit")
    p.add_argument("--skip-if-unavailable", action="store_true",
                   help="exit 0 instead of 77 when the VM cannot be had here")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="show the guest console and the qemu command line")
    args = p.parse_args(own)
    args.vcan = args.vcan or ["vcan0"]
    for item in args.env:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=.*", item, re.S):
            p.error(f"--env wants NAME=VALUE, not {item!r}")
    for name in args.vcan:
        if not re.fullmatch(r"[A-Za-z0-9_.-]{1,15}", name):
            p.error(f"bad interface name {name!r}")
    args.cache_dir = args.cache_dir.resolve()
    return args, pytest_args


def main(argv: list[str] | None = None) -> int:
    args, pytest_args = parse(sys.argv[1:] if argv is None else argv)

    def interrupted(signum, _frame):
        raise Interrupted(signum)

    signal.signal(signal.SIGTERM, interrupted)
    signal.signal(signal.SIGHUP, interrupted)
    try:
        return run_vm(args, pytest_args)
    except KeyboardInterrupt:
        log("interrupted: qemu stopped, temporary files removed")
        return 130
    except Interrupted as exc:
        log(f"stopped by signal {exc.signum}: qemu stopped, temporary files removed")
        return 128 + exc.signum


if __name__ == "__main__":
    sys.exit(main())
