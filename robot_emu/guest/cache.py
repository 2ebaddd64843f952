"""The guest's host prerequisites, its kernel (fetched and unpacked, never installed)
and the cache they live in; the errors of the package."""
from __future__ import annotations

import contextlib
import fcntl
import gzip
import json
import lzma
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path
from typing import Callable, Iterable

from robot_errors import RobotEmuError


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


class GuestError(RobotEmuError, RuntimeError):
    """The guest could not be prepared, booted, or gave no exit status."""


class PrerequisiteError(GuestError):
    """A host prerequisite (Debian package, cache) is missing."""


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
        from .initramfs import initramfs_path    # it builds on this module's facts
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
