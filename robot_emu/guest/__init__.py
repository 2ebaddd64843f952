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
  and a generated ``/init``. It is built with the standard library (the cpio
  "newc" writer of ``initramfs``) and cached under a hash of its contents (the
  ``/init`` text, busybox, the modules), so changing any of them rebuilds it.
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

Only the standard library is used (and the project's stdlib-only
``robot_errors`` and ``robot_bus.realtime``), so ``--prepare`` runs before any
venv exists: ``python tools/vcan_guest.py --prepare``.  Modules: ``cache``
(prerequisites, the kernel, the cache), ``initramfs``, ``qemu`` (running a
command), ``cli``.
"""
from __future__ import annotations

from .cache import (GUEST_RESULTS, GUEST_SCRATCH, GuestError, PrerequisiteError, cache_dir,
                    guest_available, prepare)
from .qemu import GuestResult, guest_env, run_in_guest, stop_process

__all__ = ["GUEST_RESULTS", "GUEST_SCRATCH", "GuestError", "GuestResult", "PrerequisiteError",
           "cache_dir", "guest_available", "guest_env", "prepare", "run_in_guest", "stop_process"]
