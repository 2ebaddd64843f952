#!/usr/bin/env python3
"""Run one command in a throwaway QEMU guest that has real SocketCAN.

The host kernel here has no SocketCAN (``socket(AF_CAN, ...)`` fails with
errno 97), so this boots a Debian kernel under QEMU software emulation (TCG),
brings up ``vcan0`` and ``vcan1`` (CAN FD capable, mtu 72) and runs ONE
command there, with the host's root file system as the guest's root.

How the guest is put together:

- kernel: the image package that ``apt-cache depends linux-image-amd64``
  names, fetched with ``apt-get download`` and unpacked with ``dpkg -x`` into
  the cache (never installed). Only the kernel and the modules the guest
  loads are kept. The kernel is kept as the uncompressed ELF ``vmlinux``
  taken out of ``vmlinuz`` when the kernel has CONFIG_PVH: QEMU then enters
  it directly, which saves the ~5 s the bzImage spends decompressing itself
  under TCG. Modules are decompressed (``.ko.xz``/``.ko.zst``/``.ko.gz``
  become ``.ko``) because busybox insmod takes plain ``.ko`` only.
- initramfs: a static busybox, those modules in dependency order (from
  each module's ``.modinfo``: the unpacked package has no ``modules.dep``)
  and a generated ``/init``. It is built with the standard library (cpio
  "newc" writer below) and cached under a hash of its contents, so changing
  this file or busybox rebuilds it.
- ``/init`` loads virtio, 9p and CAN modules, mounts the host ``/`` read-only
  over 9p (tag ``hostroot``) at ``/newroot``, a tmpfs over ``/newroot/run``
  (scratch: ``/run/guest-scratch``, which becomes ``TMPDIR``), a second,
  writable 9p share (tag ``results``, a host temp dir) at
  ``/run/guest-results``, proc/sys/dev/devpts/dev-shm, sets up ``lo``
  (multicast on, ``224.0.0.0/4`` routed to it) and vcan0/vcan1, then runs the
  host-written ``/run/guest-results/cmd.sh`` under ``chroot /newroot`` and
  writes the exit status next to it before ``poweroff -f``.
  ``/tmp`` is NOT covered by a tmpfs: a venv in the host's /tmp stays visible.
- the command runs in ``cwd`` (default: the host's current directory) with
  ``env -i`` and: the host's PATH, HOME, LANG/LC_*, VIRTUAL_ENV, PYTHONPATH
  and CI when set, TMPDIR=/run/guest-scratch, MPLCONFIGDIR under it,
  ROBOT_EMU_IN_GUEST=1, then the caller's extra variables. stdin is
  /dev/null; stdout and stderr go to files in the results share, which the
  host reads (and streams, for the CLI) while the guest runs.
- QEMU: ``-accel tcg -cpu max`` (``-cpu max`` because numpy/Pinocchio die
  with "Illegal instruction" on the default model; KVM hangs here),
  ``-nic none`` (nothing leaves the machine), ``-no-reboot`` plus
  ``panic=-1`` so any guest failure ends QEMU. QEMU is killed on timeout,
  Ctrl-C, SIGTERM (CLI) and exceptions, and gets PR_SET_PDEATHSIG so it dies
  with its parent.

Only the standard library is used, so ``--prepare`` runs before any venv
exists. Importable: ``run_in_guest``, ``guest_available``, ``prepare``,
``GuestResult``, ``GuestError``.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import gzip
import hashlib
import io
import json
import lzma
import os
import shlex
import shutil
import signal
import stat
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path
from typing import Callable, Iterable

# Host commands the tool and its users need -> the Debian package providing them.
REQUIRED_COMMANDS = {
    "qemu-system-x86_64": "qemu-system-x86",
    "candump": "can-utils",
    "cansend": "can-utils",
}
BUSYBOX_PACKAGE = "busybox-static"
PREPARE_COMMANDS = {"apt-get": "apt", "apt-cache": "apt", "dpkg": "dpkg"}

# Modules /init loads, in the order the recipe names them; the real load
# order comes from each module's "depends=" (dependencies first) and /init
# retries in a few passes anyway. OPTIONAL ones are loaded when the kernel has
# them (can-bcm: python-can's send_periodic on socketcan; can-gw: cangw).
BOOT_MODULES = ["virtio", "virtio_ring", "virtio_pci_legacy_dev", "virtio_pci_modern_dev",
                "virtio_pci", "netfs", "fscache", "9pnet", "9pnet_virtio", "9p"]
CAN_MODULES = ["can", "can-raw", "can-dev", "vcan"]
OPTIONAL_MODULES = ["can-bcm", "can-gw"]
VCAN_INTERFACES = ["vcan0", "vcan1"]
VCAN_MTU = 72  # CAN FD (struct canfd_frame)

GUEST_SCRATCH = "/run/guest-scratch"
GUEST_RESULTS = "/run/guest-results"
NINEP_MSIZE = 512000  # the 6.1 virtio 9p transport's maximum
KERNEL_CMDLINE = "console=ttyS0 panic=-1 quiet loglevel=3 mitigations=off"
TIMEOUT_EXIT = 124
PREREQ_EXIT = 2
POLL_S = 0.05


class GuestError(RuntimeError):
    """The guest could not be prepared, booted, or gave no exit status."""


class PrerequisiteError(GuestError):
    """A host prerequisite (Debian package, cache) is missing."""


@dataclasses.dataclass
class GuestResult:
    """What one command did in the guest.

    returncode is the command's exit status (124 with timed_out=True if the
    timeout struck first); boot_s is host wall time from QEMU start until the
    guest was about to run the command; wall_s is host wall time for the
    whole run.
    """
    returncode: int
    stdout: str
    stderr: str
    boot_s: float
    wall_s: float
    timed_out: bool = False


# --------------------------------------------------------------------------
# host prerequisites and the cache

def cache_dir() -> Path:
    """$ROBOT_EMU_GUEST_CACHE, else ~/.cache/robot-emu/vcan-guest."""
    env = os.environ.get("ROBOT_EMU_GUEST_CACHE")
    if env:
        return Path(env).expanduser()
    return Path.home() / ".cache" / "robot-emu" / "vcan-guest"


def _elf_is_static(path: Path) -> bool:
    """True for an ELF file without a PT_INTERP program header."""
    with open(path, "rb") as f:
        head = f.read(64)
        if head[:4] != b"\x7fELF" or head[4] != 2:  # 64-bit ELF only
            return False
        endian = "<" if head[5] == 1 else ">"
        phoff, = struct.unpack_from(endian + "Q", head, 0x20)
        phentsize, phnum = struct.unpack_from(endian + "HH", head, 0x36)
        for i in range(phnum):
            f.seek(phoff + i * phentsize)
            p_type, = struct.unpack(endian + "I", f.read(4))
            if p_type == 3:  # PT_INTERP
                return False
    return True


def find_static_busybox() -> Path | None:
    for cand in ("/bin/busybox", "/usr/bin/busybox", shutil.which("busybox")):
        if cand and os.path.isfile(cand) and _elf_is_static(Path(cand)):
            return Path(cand)
    return None


def missing_packages() -> list[str]:
    """Debian packages whose commands the guest needs but the host lacks."""
    missing = []
    for cmd, pkg in REQUIRED_COMMANDS.items():
        if shutil.which(cmd) is None and pkg not in missing:
            missing.append(pkg)
    if find_static_busybox() is None:
        missing.append(BUSYBOX_PACKAGE)
    return missing


def _read_current(cache: Path) -> dict | None:
    """The manifest of the prepared kernel, or None if none is complete."""
    try:
        name = (cache / "current").read_text().strip()
        manifest = json.loads((cache / name / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    kdir = cache / name
    if not _read_current_dir(kdir):
        return None
    manifest["dir"] = str(kdir)
    return manifest


def _missing_message(missing: list[str]) -> str:
    return (f"missing Debian package{'s' if len(missing) > 1 else ''}: {' '.join(missing)} "
            f"(install with: apt-get install {' '.join(missing)})")


def guest_available(prepare_if_missing: bool = False) -> tuple[bool, str]:
    """(True, "") if run_in_guest can boot a guest now, else (False, why).

    With prepare_if_missing=True a missing kernel/initramfs cache is fetched
    and built (needs apt and the network) instead of being reported.
    """
    if sys.platform != "linux":
        return False, "the QEMU guest tool runs on Linux hosts only"
    missing = missing_packages()
    if missing:
        return False, _missing_message(missing)
    if _read_current(cache_dir()) is None:
        if not prepare_if_missing:
            return False, (f"no guest kernel prepared in {cache_dir()}: "
                           "run python3 tools/vcan_guest.py --prepare")
        try:
            prepare()
        except GuestError as exc:
            return False, f"preparing the guest failed: {exc}"
    return True, ""


def _run_checked(argv: list[str], cwd: Path | None = None) -> str:
    proc = subprocess.run(argv, cwd=cwd, stdin=subprocess.DEVNULL, capture_output=True,
                          text=True)
    if proc.returncode != 0:
        raise GuestError(f"{' '.join(argv)} failed ({proc.returncode}): "
                         + (proc.stderr.strip() or proc.stdout.strip()))
    return proc.stdout


def kernel_package_name() -> str:
    """The image package linux-image-amd64 depends on (apt-cache depends)."""
    out = _run_checked(["apt-cache", "depends", "linux-image-amd64"])
    for line in out.splitlines():
        line = line.strip().lstrip("|")
        if line.startswith("Depends:"):
            name = line.split(":", 1)[1].strip()
            if name.startswith("linux-image-"):
                return name
    raise GuestError("apt-cache depends linux-image-amd64 names no linux-image-* package "
                     "(run apt-get update?)")


def _norm(modname: str) -> str:
    return modname.replace("-", "_")


def _module_stem(path: str) -> str:
    name = os.path.basename(path)
    return name.split(".ko", 1)[0]


def _modinfo(data: bytes) -> dict[str, str]:
    """The key=value strings of a module's .modinfo ELF section."""
    if data[:4] != b"\x7fELF" or data[4] != 2:
        raise GuestError("not a 64-bit ELF kernel module")
    e = "<" if data[5] == 1 else ">"
    shoff, = struct.unpack_from(e + "Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from(e + "HHH", data, 0x3A)

    def section(i: int) -> tuple[int, int, int]:
        name, _type, _flags, _addr, off, size = struct.unpack_from(e + "IIQQQQ", data,
                                                                   shoff + i * shentsize)
        return name, off, size

    _, stroff, _ = section(shstrndx)
    info: dict[str, str] = {}
    for i in range(shnum):
        name, off, size = section(i)
        if data[stroff + name:data.index(b"\0", stroff + name)] == b".modinfo":
            for item in data[off:off + size].split(b"\0"):
                k, sep, v = item.decode("utf-8", "replace").partition("=")
                if sep:
                    info.setdefault(k, v)
    return info


def _read_module(path: Path) -> bytes:
    """A module file's contents, decompressed (.ko, .ko.xz, .ko.gz, .ko.zst)."""
    name = path.name
    if name.endswith(".ko"):
        return path.read_bytes()
    if name.endswith(".ko.xz"):
        return lzma.decompress(path.read_bytes())
    if name.endswith(".ko.gz"):
        return gzip.decompress(path.read_bytes())
    if name.endswith(".ko.zst"):
        if shutil.which("zstd") is None:
            raise PrerequisiteError(f"{name} is zstd-compressed: apt-get install zstd")
        return subprocess.run(["zstd", "-dc", str(path)], capture_output=True,
                              check=True).stdout
    raise GuestError(f"unknown module format: {path}")


def resolve_modules(moddir: Path, wanted: Iterable[str],
                    optional: Iterable[str] = ()) -> list[tuple[str, bytes]]:
    """(file name, decompressed contents) of the wanted modules and their
    dependencies, dependencies first. The unpacked package has no
    modules.dep (depmod makes it at install time), so dependencies come from
    each module's own .modinfo "depends=". Built-in modules (modules.builtin)
    are skipped; a wanted module that is neither is an error, an optional
    one is dropped."""
    by_name: dict[str, Path] = {}
    for path in (moddir / "kernel").rglob("*.ko*"):
        by_name[_norm(_module_stem(path.name))] = path
    builtin = set()
    with contextlib.suppress(OSError):
        builtin = {_norm(_module_stem(p)) for p in (moddir / "modules.builtin").read_text().split()}
    order: list[tuple[str, bytes]] = []
    seen: set[str] = set()

    def visit(key: str, chain: tuple[str, ...]) -> None:
        if key in seen or key in builtin:
            return
        if key in chain:
            raise GuestError(f"module dependency cycle: {' -> '.join(chain + (key,))}")
        path = by_name.get(key)
        if path is None:
            raise GuestError(f"kernel module {key} (needed by {' -> '.join(chain) or 'the guest'}) "
                             "is neither in the package nor built in")
        data = _read_module(path)
        for dep in filter(None, _modinfo(data).get("depends", "").split(",")):
            visit(_norm(dep), chain + (key,))
        seen.add(key)
        order.append((_module_stem(path.name) + ".ko", data))

    for name in wanted:
        visit(_norm(name), ())
    for name in optional:
        if _norm(name) in by_name:
            visit(_norm(name), ())
    return order


@contextlib.contextmanager
def _locked(cache: Path):
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def prepare(log: Callable[[str], None] = lambda s: None) -> dict:
    """Fetch and unpack the guest kernel into the cache (if not already
    there) and build the initramfs. Returns the manifest. Idempotent."""
    if find_static_busybox() is None:
        raise PrerequisiteError(_missing_message([BUSYBOX_PACKAGE]))
    cache = cache_dir()
    with _locked(cache):
        current = _read_current(cache)
        missing = [p for cmd, p in PREPARE_COMMANDS.items() if shutil.which(cmd) is None]
        if missing and current is None:
            raise PrerequisiteError(_missing_message(sorted(set(missing))))
        try:
            pkg = kernel_package_name()
        except (GuestError, OSError) as exc:
            if current is None:
                raise
            pkg = current["package"]  # e.g. no package lists: keep what is cached
            log(f"{exc}; keeping the cached {pkg}")
        kdir = cache / pkg
        if current is None or current["package"] != pkg:
            if not _read_current_dir(kdir):
                _fetch_kernel(pkg, cache, log)
            (cache / "current.tmp").write_text(pkg + "\n")
            os.replace(cache / "current.tmp", cache / "current")
        else:
            log(f"kernel {pkg} already in {kdir}")
        manifest = _read_current(cache)
        assert manifest is not None
        path = initramfs_path(manifest, build=True, prune=True)
        log(f"initramfs {path}")
        _prune_old(cache, keep=pkg)
    return manifest


def _read_current_dir(kdir: Path) -> bool:
    try:
        manifest = json.loads((kdir / "manifest.json").read_text())
        return (kdir / manifest["kernel"]).is_file() and all(
            (kdir / "modules" / m).is_file() for m in manifest["modules"])
    except (OSError, ValueError, KeyError):
        return False


def _fetch_kernel(pkg: str, cache: Path, log: Callable[[str], None]) -> None:
    work = Path(tempfile.mkdtemp(prefix="fetch-", dir=cache))
    try:
        log(f"apt-get download {pkg}")
        try:
            _run_checked(["apt-get", "download", pkg], cwd=work)
        except GuestError as exc:
            raise GuestError(f"{exc} (stale package lists? run apt-get update)") from None
        debs = list(work.glob("*.deb"))
        if len(debs) != 1:
            raise GuestError(f"apt-get download {pkg} left {len(debs)} .deb files")
        tree = work / "tree"
        log(f"dpkg -x {debs[0].name}")
        _run_checked(["dpkg", "-x", str(debs[0]), str(tree)])
        kvers = sorted(p.name for p in (tree / "lib" / "modules").iterdir()) \
            if (tree / "lib" / "modules").is_dir() else []
        if len(kvers) != 1:
            raise GuestError(f"{pkg}: expected one lib/modules/<version>, found {kvers}")
        kver = kvers[0]
        moddir = tree / "lib" / "modules" / kver
        vmlinuz = tree / "boot" / f"vmlinuz-{kver}"
        if not vmlinuz.is_file():
            raise GuestError(f"{pkg} has no boot/vmlinuz-{kver}")
        order = resolve_modules(moddir, BOOT_MODULES + CAN_MODULES, OPTIONAL_MODULES)
        stage = work / "stage"
        (stage / "modules").mkdir(parents=True)
        kernel = "vmlinuz"
        config = tree / "boot" / f"config-{kver}"
        if config.is_file() and "\nCONFIG_PVH=y\n" in config.read_text():
            elf = extract_vmlinux(vmlinuz.read_bytes())
            if elf is not None:
                (stage / "vmlinux").write_bytes(elf)
                kernel = "vmlinux"
        if kernel == "vmlinuz":  # no PVH entry: QEMU boots the bzImage, slower
            shutil.copyfile(vmlinuz, stage / "vmlinuz")
        names = []
        for name, data in order:
            (stage / "modules" / name).write_bytes(data)
            names.append(name)
        deb_version = _run_checked(["dpkg-deb", "-f", str(debs[0]), "Version"]).strip() \
            if shutil.which("dpkg-deb") else ""
        manifest = {"package": pkg, "deb_version": deb_version, "kernel_release": kver,
                    "kernel": kernel, "modules": names}
        (stage / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
        dest = cache / pkg
        if dest.exists():
            shutil.rmtree(dest)
        os.replace(stage, dest)
        log(f"kernel {kver} ({len(names)} modules) in {dest}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def extract_vmlinux(bzimage: bytes) -> bytes | None:
    """The uncompressed ELF kernel inside a bzImage (xz or gzip payload), or
    None. QEMU boots such an ELF through its PVH entry point directly, which
    skips the in-guest decompression: ~5 s of an ~9 s boot under TCG."""
    for magic, make in ((b"\xfd7zXZ\x00", lambda: lzma.LZMADecompressor(lzma.FORMAT_XZ)),
                        (b"\x1f\x8b\x08", lambda: zlib.decompressobj(31))):
        start = bzimage.find(magic)
        while start != -1:
            try:
                out = make().decompress(bzimage[start:])
            except (lzma.LZMAError, zlib.error):
                out = b""
            if out[:4] == b"\x7fELF":
                return out
            start = bzimage.find(magic, start + 1)
    return None


def _prune_old(cache: Path, keep: str) -> None:
    for p in cache.iterdir():
        if p.is_dir() and p.name.startswith("linux-image-") and p.name != keep:
            shutil.rmtree(p, ignore_errors=True)
        if p.is_dir() and p.name.startswith("fetch-"):
            shutil.rmtree(p, ignore_errors=True)


# --------------------------------------------------------------------------
# initramfs

def _init_script(modules: list[str]) -> str:
    """The guest's /init (busybox sh). See the module docstring."""
    mods = " ".join(f"{m}:{_norm(_module_stem(m))}" for m in modules)
    vcans = " ".join(VCAN_INTERFACES)
    return f"""#!/bin/busybox sh
# /init of the vcan guest, generated by tools/vcan_guest.py
/bin/busybox --install -s /bin
export PATH=/bin
R=/newroot{GUEST_RESULTS}
log() {{ echo "vcan-guest: $*"; }}
die() {{
    log "FATAL: $*"
    [ -d "$R" ] && echo "$*" > "$R/guest-error"
    sync; poweroff -f; echo o > /proc/sysrq-trigger; exit 1
}}
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
for pass in 1 2 3 4; do  # file:sysfs-name, dependencies first; retried in case
    pending=
    for m in {mods}; do
        [ -d "/sys/module/${{m#*:}}" ] && continue
        insmod "/lib/modules/${{m%:*}}" 2>/tmp/insmod.err || pending="$pending ${{m%:*}}"
    done
    [ -z "$pending" ] && break
done
[ -n "$pending" ] && log "modules not loaded:$pending: $(cat /tmp/insmod.err)"
mkdir -p /newroot
mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize={NINEP_MSIZE},cache=loose hostroot /newroot \\
    || die "mounting the host root over 9p failed"
mount -t tmpfs -o mode=0755,size=50% tmpfs /newroot/run || die "tmpfs on /run failed"
mkdir -p /newroot{GUEST_SCRATCH} /newroot{GUEST_RESULTS}
chmod 1777 /newroot{GUEST_SCRATCH}
mount -t 9p -o trans=virtio,version=9p2000.L,msize={NINEP_MSIZE},cache=none results /newroot{GUEST_RESULTS} \\
    || die "mounting the results share failed"
mount -t proc proc /newroot/proc || die "proc"
mount -t sysfs sysfs /newroot/sys || die "sysfs"
mount -t devtmpfs devtmpfs /newroot/dev || die "devtmpfs"
mkdir -p /newroot/dev/pts /newroot/dev/shm
mount -t devpts -o newinstance,ptmxmode=0666 devpts /newroot/dev/pts
mount -t tmpfs -o mode=1777 tmpfs /newroot/dev/shm
ip link set lo up || die "lo up"
ip link set lo multicast on || log "lo multicast on failed"
ip route add 224.0.0.0/4 dev lo || log "224.0.0.0/4 route failed"
for v in {vcans}; do
    ip link add dev $v type vcan && ip link set $v mtu {VCAN_MTU} && ip link set up $v \\
        || die "bringing up $v failed"
done
cat /proc/uptime > "$R/booted"
chroot /newroot /bin/sh {GUEST_RESULTS}/cmd.sh
echo $? > "$R/status.tmp" && mv "$R/status.tmp" "$R/status"
sync
poweroff -f
echo o > /proc/sysrq-trigger
"""


class _Cpio:
    """Minimal cpio "newc" writer (what the kernel unpacks as initramfs)."""

    def __init__(self) -> None:
        self.buf = io.BytesIO()
        self.ino = 1

    def _entry(self, name: str, mode: int, data: bytes = b"", rdev: tuple[int, int] = (0, 0),
               nlink: int = 1) -> None:
        encoded = name.encode() + b"\0"
        fields = [self.ino, mode, 0, 0, nlink, 0, len(data), 0, 0, rdev[0], rdev[1],
                  len(encoded), 0]
        self.ino += 1
        self.buf.write(b"070701" + b"".join(b"%08X" % f for f in fields) + encoded)
        self.buf.write(b"\0" * (-(110 + len(encoded)) % 4))
        self.buf.write(data)
        self.buf.write(b"\0" * (-len(data) % 4))

    def dir(self, name: str) -> None:
        self._entry(name, stat.S_IFDIR | 0o755, nlink=2)

    def file(self, name: str, data: bytes, mode: int = 0o644) -> None:
        self._entry(name, stat.S_IFREG | mode, data)

    def chardev(self, name: str, major: int, minor: int) -> None:
        self._entry(name, stat.S_IFCHR | 0o600, rdev=(major, minor))

    def finish(self) -> bytes:
        self._entry("TRAILER!!!", 0)
        self.buf.write(b"\0" * (-self.buf.tell() % 512))
        return self.buf.getvalue()


def initramfs_path(manifest: dict, build: bool = True, prune: bool = False) -> Path:
    """The cached initramfs for this kernel, this /init and this busybox,
    built if missing (and build=True). The name holds a hash of its inputs,
    so concurrent builders write the same bytes; prune=True (--prepare, under
    the cache lock) removes initramfs files of other inputs."""
    busybox = find_static_busybox()
    if busybox is None:
        raise PrerequisiteError(f"no static busybox: apt-get install {BUSYBOX_PACKAGE}")
    kdir = Path(manifest["dir"])
    init = _init_script(manifest["modules"]).encode()
    bb = busybox.read_bytes()
    h = hashlib.sha256(init + bb)
    mods = []
    for m in manifest["modules"]:
        data = (kdir / "modules" / m).read_bytes()
        h.update(m.encode() + data)
        mods.append((m, data))
    path = kdir / f"initramfs-{h.hexdigest()[:16]}.cpio"
    if prune:
        for old in kdir.glob("initramfs-*.cpio"):
            if old != path:
                old.unlink(missing_ok=True)
    if path.is_file() or not build:
        return path
    cpio = _Cpio()
    for d in ("bin", "dev", "proc", "sys", "tmp", "newroot", "lib", "lib/modules"):
        cpio.dir(d)
    cpio.chardev("dev/console", 5, 1)
    cpio.chardev("dev/null", 1, 3)
    cpio.file("bin/busybox", bb, 0o755)
    cpio.file("init", init, 0o755)
    for m, data in mods:
        cpio.file(f"lib/modules/{m}", data)
    fd, tmp = tempfile.mkstemp(prefix="initramfs-", suffix=".tmp", dir=kdir)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(cpio.finish())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    return path


# --------------------------------------------------------------------------
# running a command

ENV_PASSTHROUGH = ("PATH", "HOME", "LANG", "LC_ALL", "LC_CTYPE", "VIRTUAL_ENV", "PYTHONPATH",
                   "CI")


def guest_env(extra: dict | None = None) -> dict[str, str]:
    """The command's environment in the guest (see the module docstring)."""
    env = {k: os.environ[k] for k in ENV_PASSTHROUGH if k in os.environ}
    env.setdefault("PATH", "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin")
    env.setdefault("HOME", "/root")
    env["TMPDIR"] = GUEST_SCRATCH
    env["MPLCONFIGDIR"] = GUEST_SCRATCH + "/matplotlib"
    env["ROBOT_EMU_IN_GUEST"] = "1"
    # QEMU 7.2's TCG emulation of AVX2 crashes numpy's AVX2 sort (np.argsort ->
    # SIGSEGV, seen in Debian 12's qemu-system-x86): keep numpy below x86-64-v3.
    env["NPY_DISABLE_CPU_FEATURES"] = "X86_V3"
    for k, v in (extra or {}).items():
        if not k or "=" in k:
            raise ValueError(f"bad environment variable name: {k!r}")
        env[str(k)] = str(v)
    return env


def _command_script(argv: list[str], cwd: str, env: dict[str, str]) -> str:
    envcmd = "/usr/bin/env" if os.path.exists("/usr/bin/env") else "env"
    assigns = " ".join(shlex.quote(f"{k}={v}") for k, v in env.items())
    return (f"# written by tools/vcan_guest.py, run by the guest's /init under chroot\n"
            f"exec </dev/null >{GUEST_RESULTS}/stdout 2>{GUEST_RESULTS}/stderr\n"
            f"cd {shlex.quote(cwd)} || exit 125\n"
            f"exec {envcmd} -i {assigns} {' '.join(shlex.quote(a) for a in argv)}\n")


def _pdeathsig() -> None:  # runs in the child between fork and exec
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=3)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


RUN_DIR_PREFIX = "vcan-guest-"


def _remove_stale_run_dirs() -> None:
    """Remove results dirs left by runs whose process was SIGKILLed (QEMU
    itself dies with its parent through PR_SET_PDEATHSIG)."""
    tmp = Path(tempfile.gettempdir())
    for p in tmp.glob(RUN_DIR_PREFIX + "*-*"):
        pid = p.name[len(RUN_DIR_PREFIX):].split("-", 1)[0]
        if not pid.isdigit() or not p.is_dir():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
        except PermissionError:
            pass


def run_in_guest(argv: list[str], *, timeout_s: float, cwd: str | None = None,
                 env: dict | None = None, memory_mb: int = 1024, smp: int = 2,
                 keep_logs: str | os.PathLike | None = None,
                 on_output: Callable[[str, bytes], None] | None = None) -> GuestResult:
    """Boot a guest, run argv there, power it off, and return the result.

    timeout_s bounds the whole run (boot included); on expiry QEMU is killed
    and the result has returncode 124 and timed_out=True. cwd defaults to the
    host's current directory (the same path in the guest). env adds to (and
    overrides) guest_env(). keep_logs copies the console log, the QEMU
    command line and the result files into that directory. on_output, if
    given, is called with ("stdout"|"stderr", bytes) as output arrives.
    Raises PrerequisiteError if a package or the prepared cache is missing,
    GuestError if the guest died without an exit status.
    """
    if not argv:
        raise ValueError("argv is empty")
    t0 = time.monotonic()
    missing = missing_packages()
    if missing:
        raise PrerequisiteError(_missing_message(missing))
    manifest = _read_current(cache_dir())
    if manifest is None:
        raise PrerequisiteError(f"no guest kernel prepared in {cache_dir()}: "
                                "run python3 tools/vcan_guest.py --prepare")
    initrd = initramfs_path(manifest, build=True)
    cwd = os.path.abspath(cwd if cwd is not None else os.getcwd())
    _remove_stale_run_dirs()
    results = Path(tempfile.mkdtemp(prefix=f"{RUN_DIR_PREFIX}{os.getpid()}-"))
    proc = None
    try:
        (results / "cmd.sh").write_text(_command_script(list(map(str, argv)), cwd, guest_env(env)))
        console = results / "console.log"
        qemu = ["qemu-system-x86_64", "-accel", "tcg", "-cpu", "max",
                "-m", str(int(memory_mb)), "-smp", str(int(smp)),
                "-nodefaults", "-no-user-config", "-display", "none", "-vga", "none",
                "-monitor", "none", "-serial", f"file:{console}",
                "-no-reboot", "-nic", "none",
                "-kernel", str(Path(manifest["dir"]) / manifest["kernel"]), "-initrd", str(initrd),
                "-append", KERNEL_CMDLINE,
                "-fsdev", "local,id=r,path=/,security_model=passthrough,readonly=on,multidevs=remap",
                "-device", "virtio-9p-pci,fsdev=r,mount_tag=hostroot",
                "-fsdev", f"local,id=o,path={results},security_model=none",
                "-device", "virtio-9p-pci,fsdev=o,mount_tag=results"]
        (results / "qemu.cmdline").write_text(shlex.join(qemu) + "\n")
        qemu_err = open(results / "qemu.stderr", "wb")
        t_start = time.monotonic()
        proc = subprocess.Popen(qemu, stdin=subprocess.DEVNULL, stdout=qemu_err,
                                stderr=qemu_err, start_new_session=True,
                                preexec_fn=_pdeathsig)
        qemu_err.close()
        deadline = t0 + timeout_s
        offsets = {"stdout": 0, "stderr": 0}
        boot_s = float("nan")
        timed_out = False

        def pump() -> None:
            if on_output is None:
                return
            for name in offsets:
                try:
                    with open(results / name, "rb") as f:
                        f.seek(offsets[name])
                        data = f.read()
                except FileNotFoundError:
                    continue
                if data:
                    offsets[name] += len(data)
                    on_output(name, data)

        while proc.poll() is None:
            if boot_s != boot_s and (results / "booted").exists():
                boot_s = time.monotonic() - t_start
            pump()
            if time.monotonic() >= deadline:
                timed_out = True
                _stop(proc)
                break
            time.sleep(POLL_S)
        if boot_s != boot_s and (results / "booted").exists():
            boot_s = time.monotonic() - t_start
        pump()
        wall_s = time.monotonic() - t0

        def read(name: str) -> str:
            try:
                return (results / name).read_bytes().decode("utf-8", "replace")
            except FileNotFoundError:
                return ""

        status = read("status").strip()
        if keep_logs is not None:
            keep = Path(keep_logs)
            keep.mkdir(parents=True, exist_ok=True)
            for p in results.iterdir():
                if p.is_file():
                    shutil.copyfile(p, keep / p.name)
        if timed_out and not status:
            return GuestResult(TIMEOUT_EXIT, read("stdout"), read("stderr"), boot_s, wall_s,
                               timed_out=True)
        if not status:
            tail = "\n".join(read("console.log").splitlines()[-15:])
            why = read("guest-error").strip() or f"QEMU exited with {proc.returncode}"
            qerr = read("qemu.stderr").strip()
            raise GuestError(f"the guest gave no exit status: {why}"
                             + (f"\nqemu: {qerr}" if qerr else "")
                             + (f"\nconsole tail:\n{tail}" if tail else
                                "\nthe console is empty: the kernel never started "
                                "(too little --memory-mb?)"))
        return GuestResult(int(status), read("stdout"), read("stderr"), boot_s, wall_s)
    finally:
        if proc is not None:
            _stop(proc)
        shutil.rmtree(results, ignore_errors=True)


# --------------------------------------------------------------------------
# CLI

def _check() -> int:
    ok = True
    for cmd, pkg in REQUIRED_COMMANDS.items():
        path = shutil.which(cmd)
        ok &= path is not None
        print(f"{'ok' if path else 'MISSING':8} {cmd:22} {path or 'apt-get install ' + pkg}")
    bb = find_static_busybox()
    ok &= bb is not None
    print(f"{'ok' if bb else 'MISSING':8} {'static busybox':22} "
          f"{bb or 'apt-get install ' + BUSYBOX_PACKAGE}")
    for cmd, pkg in PREPARE_COMMANDS.items():
        path = shutil.which(cmd)
        print(f"{'ok' if path else 'missing':8} {cmd + ' (for --prepare)':22} "
              f"{path or 'apt-get install ' + pkg}")
    cache = cache_dir()
    manifest = _read_current(cache)
    if manifest is None:
        ok = False
        print(f"{'MISSING':8} {'guest kernel':22} none in {cache}: run --prepare")
    else:
        print(f"{'ok':8} {'guest kernel':22} {manifest['package']} {manifest['deb_version']} "
              f"in {manifest['dir']}")
        try:
            initrd = initramfs_path(manifest, build=False)
            there = initrd.is_file()
            print(f"{'ok' if there else 'stale':8} {'initramfs':22} "
                  f"{initrd if there else 'rebuilt on next run or --prepare'}")
        except PrerequisiteError:
            pass
    print("ready" if ok else "not ready")
    return 0 if ok else 1


def _parse_env(items: list[str]) -> dict[str, str]:
    env = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise argparse.ArgumentTypeError(f"--env wants K=V, got {item!r}")
        env[k] = v
    return env


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vcan_guest.py",
        description="Run ONE command in a throwaway QEMU (TCG) guest with real SocketCAN: "
                    "vcan0 and vcan1 up with mtu 72 (CAN FD), lo up with multicast, the host's "
                    "/ shared read-only as the guest's root, TMPDIR on a scratch tmpfs. "
                    "Prints the command's stdout/stderr and exits with its status.",
        epilog="Exit status: the command's; 124 on timeout; 2 if a prerequisite is missing. "
               "Cache: $ROBOT_EMU_GUEST_CACHE or ~/.cache/robot-emu/vcan-guest. "
               "Example: python tools/vcan_guest.py -- candump -n 1 vcan0")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--prepare", action="store_true",
                      help="only fetch/unpack the guest kernel and build the initramfs into the "
                           "cache (needs apt and the network), then exit")
    mode.add_argument("--check", action="store_true",
                      help="print which prerequisites and cache entries are present or missing; "
                           "exit 0 if a guest can boot")
    p.add_argument("--timeout-s", type=float, default=600.0, metavar="S",
                   help="kill the guest after S seconds of wall time, boot included, and exit "
                        "124 (default: %(default)s)")
    p.add_argument("--cwd", metavar="DIR",
                   help="directory to run the command in (default: the current directory; "
                        "the host's paths are the guest's)")
    p.add_argument("--env", action="append", default=[], metavar="K=V",
                   help="set an environment variable for the command (repeatable); adds to "
                        "PATH, HOME, LANG, VIRTUAL_ENV, PYTHONPATH, CI from the host and "
                        f"TMPDIR={GUEST_SCRATCH}")
    p.add_argument("--memory-mb", type=int, default=1024, metavar="MB",
                   help="guest memory (default: %(default)s)")
    p.add_argument("--smp", type=int, default=2, metavar="N",
                   help="guest CPUs (default: %(default)s)")
    p.add_argument("--keep-logs", metavar="DIR",
                   help="copy the console log, QEMU command line, cmd.sh and result files "
                        "into DIR")
    p.add_argument("--times", action="store_true",
                   help="after the command, print the boot and total wall times to stderr")
    p.add_argument("--debug", action="store_true",
                   help="show a traceback instead of one 'error: ...' line")
    p.add_argument("command", nargs=argparse.REMAINDER, metavar="-- COMMAND ARGS...",
                   help="the command to run in the guest, after '--'")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if "--" in argv:
        i = argv.index("--")
        args = parser.parse_args(argv[:i])
        if args.command:
            parser.error(f"unexpected arguments before '--': {args.command}")
        args.command = argv[i + 1:]
    else:
        args = parser.parse_args(argv)
    try:
        if args.check:
            return _check()
        if args.prepare:
            prepare(log=lambda s: print(f"vcan_guest: {s}", file=sys.stderr))
            return 0
        if not args.command:
            parser.error("no command given (put it after '--')")
        env = _parse_env(args.env)

        def on_output(name: str, data: bytes) -> None:
            stream = sys.stdout if name == "stdout" else sys.stderr
            stream.buffer.write(data)
            stream.flush()

        def on_term(signum, frame):
            raise KeyboardInterrupt
        signal.signal(signal.SIGTERM, on_term)
        signal.signal(signal.SIGHUP, on_term)
        missing = missing_packages()
        if missing:
            raise PrerequisiteError(_missing_message(missing))
        if _read_current(cache_dir()) is None:
            print("vcan_guest: no guest kernel cached yet; preparing", file=sys.stderr)
            prepare(log=lambda s: print(f"vcan_guest: {s}", file=sys.stderr))
        res = run_in_guest(args.command, timeout_s=args.timeout_s, cwd=args.cwd, env=env,
                           memory_mb=args.memory_mb, smp=args.smp, keep_logs=args.keep_logs,
                           on_output=on_output)
        if res.timed_out:
            print(f"error: timed out after {args.timeout_s:g} s (guest killed): "
                  f"{shlex.join(args.command)}", file=sys.stderr)
        elif args.times:
            print(f"vcan_guest: boot {res.boot_s:.1f} s, total {res.wall_s:.1f} s, "
                  f"exit {res.returncode}", file=sys.stderr)
        return res.returncode
    except KeyboardInterrupt:
        print("error: interrupted (guest killed)", file=sys.stderr)
        return 130
    except PrerequisiteError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return PREREQ_EXIT
    except (GuestError, OSError, ValueError, argparse.ArgumentTypeError) as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
