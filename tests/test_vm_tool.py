"""rig/vm (the throwaway SocketCAN VM) and rig/vcan-up / rig/vcan-down.

Host-side tests check the tool's logic without booting: argument parsing, the
one-line missing-prerequisite message, the initramfs (module load order,
``/init``, the cpio itself), the stage-2 script, the qemu command line, the
relay of stdout/stderr/exit status through the runner (against a fake qemu),
timeouts, and the vcan scripts' messages.  Tests marked ``vm`` really boot
the guest (a few seconds each once the packages are there; the first run
installs them with apt when root) and check real vcan0 in it.
"""

from __future__ import annotations

import json
import lzma
import os
import shutil
import tempfile
import stat
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

REPO = Path(__file__).resolve().parents[1]
RIG = REPO / "rig"
sys.path.insert(0, str(RIG / "vm.d"))

from hilvm import EXIT_TIMEOUT, EXIT_VM_FAILED, VmError, cli, guest, initramfs, kernel, prereq, qemu, runner  # noqa: E402


def _rig_vm(*args: str, env: dict[str, str] | None = None, timeout: float = 120, cwd: Path = REPO):
    return subprocess.run(
        [sys.executable, str(RIG / "vm"), *args], cwd=cwd, env=env, timeout=timeout,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


# --- argument parsing --------------------------------------------------------------


def test_options_before_double_dash_and_command_after_it():
    args, command = cli.parse(["--timeout", "30", "--cache", "mmap", "--", "python3", "-m", "pytest", "--timeout", "5"])
    assert args.timeout == 30 and args.cache == "mmap"
    # Everything after the first "--" belongs to COMMAND, even option-like words.
    assert command == ["python3", "-m", "pytest", "--timeout", "5"]


def test_a_command_is_required_except_for_check_and_setup():
    with pytest.raises(SystemExit) as exc:
        cli.parse(["--timeout", "5"])
    assert exc.value.code == 2
    assert cli.parse(["--check"])[1] == []
    assert cli.parse(["--setup"])[1] == []


@pytest.mark.parametrize("bad", [["--timeout", "0", "--", "true"], ["--cache", "bogus", "--", "true"],
                                 ["--memory", "16", "--", "true"], ["--cpus", "0", "--", "true"]])
def test_bad_values_are_usage_errors(bad):
    with pytest.raises(SystemExit) as exc:
        cli.parse(bad)
    assert exc.value.code == 2


# --- prerequisites -----------------------------------------------------------------


def test_missing_prerequisites_are_named_with_their_packages(tmp_path):
    paths = prereq.Paths(boot=tmp_path, modules=tmp_path, busybox=(tmp_path / "busybox",), path_env=str(tmp_path))
    report = prereq.check(paths)
    assert not report.ready
    line = report.missing_line()
    assert "\n" not in line
    for package in ("qemu-system-x86", "linux-image-amd64", "busybox-static", "iproute2"):
        assert package in line


def test_missing_qemu_is_one_line_and_exit_125_without_install(tmp_path):
    # A PATH with no qemu (nor ip): rig/vm must not try apt (--install=no) and must
    # say what to install on one line.
    env = dict(os.environ, PATH=str(tmp_path))
    r = _rig_vm("--install=no", "--", "true", env=env)
    assert r.returncode == EXIT_VM_FAILED
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "qemu-system-x86" in lines[0] and "apt-get install" in lines[0]


def test_check_reports_missing_and_exits_1(tmp_path):
    r = _rig_vm("--check", env=dict(os.environ, PATH=str(tmp_path)))
    assert r.returncode == 1
    assert "MISSING" in r.stdout and "qemu-system-x86" in r.stdout.strip().splitlines()[-1]


def test_static_elf_detection(tmp_path):
    # /bin/sh on any Debian is dynamic (has PT_INTERP); a text file is not ELF.
    assert not prereq.is_static_elf(Path("/bin/sh"))
    (tmp_path / "x").write_text("#!/bin/sh\n")
    assert not prereq.is_static_elf(tmp_path / "x")


def test_newest_kernel_with_can_and_9p_is_chosen(tmp_path):
    boot, mods = tmp_path / "boot", tmp_path / "modules"
    boot.mkdir()
    for v, has_can in (("6.1.0-9-amd64", True), ("6.1.0-10-amd64", True), ("6.9.0-1-amd64", False)):
        (boot / f"vmlinuz-{v}").write_bytes(b"k")
        (mods / v).mkdir(parents=True)
        dep = "kernel/fs/9p/9p.ko:\n" + ("kernel/drivers/net/can/vcan.ko:\n" if has_can else "")
        (mods / v / "modules.dep").write_text(dep)
    found = prereq.find_kernel(prereq.Paths(boot=boot, modules=mods))
    # 6.1.0-10 > 6.1.0-9 numerically (not as strings); 6.9 lacks vcan.
    assert found is not None and found[0] == "6.1.0-10-amd64"


# --- initramfs ---------------------------------------------------------------------


def _fake_modules(tmp_path: Path) -> initramfs.KernelModules:
    root = tmp_path / "lib" / "modules" / "9.9.9"
    dep = {
        "kernel/drivers/virtio/virtio_ring.ko": [],
        "kernel/drivers/virtio/virtio.ko": ["kernel/drivers/virtio/virtio_ring.ko"],
        "kernel/drivers/virtio/virtio_pci.ko": ["kernel/drivers/virtio/virtio.ko", "kernel/drivers/virtio/virtio_ring.ko"],
        "kernel/drivers/char/virtio_console.ko": ["kernel/drivers/virtio/virtio.ko", "kernel/drivers/virtio/virtio_ring.ko"],
        "kernel/fs/netfs/netfs.ko": [],
        "kernel/fs/fscache/fscache.ko": ["kernel/fs/netfs/netfs.ko"],
        "kernel/net/9p/9pnet.ko": [],
        "kernel/net/9p/9pnet_virtio.ko": ["kernel/net/9p/9pnet.ko", "kernel/drivers/virtio/virtio.ko", "kernel/drivers/virtio/virtio_ring.ko"],
        "kernel/fs/9p/9p.ko": ["kernel/net/9p/9pnet.ko", "kernel/fs/fscache/fscache.ko", "kernel/fs/netfs/netfs.ko"],
        "kernel/net/can/can.ko": [],
        "kernel/net/can/can-raw.ko": ["kernel/net/can/can.ko"],
        "kernel/net/can/can-bcm.ko": ["kernel/net/can/can.ko"],
        "kernel/net/can/can-gw.ko": ["kernel/net/can/can.ko"],
        "kernel/net/can/can-isotp.ko.xz": ["kernel/net/can/can.ko"],
        "kernel/net/can/j1939/can-j1939.ko": ["kernel/net/can/can.ko"],
        "kernel/drivers/net/can/dev/can-dev.ko": [],
        "kernel/drivers/net/can/vcan.ko": ["kernel/drivers/net/can/dev/can-dev.ko"],
    }
    for rel in dep:
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        body = f"module {rel}".encode()
        p.write_bytes(lzma.compress(body) if rel.endswith(".xz") else body)
    (root / "modules.dep").write_text("".join(f"{k}: {' '.join(v)}\n" for k, v in dep.items()))
    (root / "modules.builtin").write_text("kernel/drivers/net/can/vxcan.ko\n")  # vxcan built in
    return initramfs.KernelModules.load("9.9.9", tmp_path / "lib" / "modules")


def test_load_order_puts_every_dependency_first_and_skips_builtins(tmp_path):
    mods = _fake_modules(tmp_path)
    order = [os.path.basename(p) for p in mods.load_order()]
    pos = {name: i for i, name in enumerate(order)}
    for rel, deps in mods.deps.items():
        name = os.path.basename(mods.paths[rel])
        for d in deps:
            assert pos[os.path.basename(d)] < pos[name], (d, name)
    assert len(order) == len(set(order)) == len(mods.paths)  # each loaded once, all needed here
    assert not any("vxcan" in n for n in order)  # built in: nothing to load


def test_a_module_the_kernel_lacks_is_an_error_naming_it(tmp_path):
    mods = _fake_modules(tmp_path)
    with pytest.raises(VmError, match="no module vcan_fd_extra"):
        mods.load_order(("vcan_fd_extra",))


def _read_newc(data: bytes) -> dict[str, tuple[int, int, int, bytes]]:
    """name -> (mode, rdevmajor, rdevminor, data) of a newc cpio archive."""
    out, i = {}, 0
    while True:
        assert data[i:i + 6] == b"070701"
        f = [int(data[i + 6 + 8 * k: i + 14 + 8 * k], 16) for k in range(13)]
        mode, size, rmaj, rmin, namesize = f[1], f[6], f[9], f[10], f[11]
        name = data[i + 110: i + 110 + namesize - 1].decode()
        i = (i + 110 + namesize + 3) & ~3
        body = data[i: i + size]
        i = (i + size + 3) & ~3
        if name == "TRAILER!!!":
            return out
        out[name] = (mode, rmaj, rmin, body)


def test_initramfs_holds_busybox_modules_console_and_an_init_loading_them_in_order(tmp_path):
    mods = _fake_modules(tmp_path)
    busybox = tmp_path / "busybox"
    busybox.write_bytes(b"\x7fELF fake busybox")
    files = _read_newc(initramfs.build(mods, busybox))
    mode, _, _, init = files["init"]
    assert stat.S_ISREG(mode) and mode & 0o111
    assert files["bin/busybox"][3] == busybox.read_bytes()
    mode, major, minor, _ = files["dev/console"]
    assert stat.S_ISCHR(mode) and (major, minor) == (5, 1)
    # The xz-compressed module is stored inflated (busybox insmod takes plain .ko).
    assert files["modules/can-isotp.ko"][3] == b"module kernel/net/can/can-isotp.ko.xz"
    script = init.decode()
    loop = next(line for line in script.splitlines() if line.startswith("for m in "))
    listed = loop[len("for m in "):].removesuffix("; do").split()
    assert listed == [os.path.basename(p).split(".ko")[0] + ".ko" for p in mods.load_order()]
    assert all(f"modules/{m}" in files for m in listed)
    assert "mount -t 9p" in script and "trans=virtio" in script and initramfs.MOUNT_TAG in script
    assert 'exec switch_root /newroot /bin/sh "$STAGE2"' in script
    sh = shutil.which("sh")
    assert subprocess.run([sh, "-n", "-c", script]).returncode == 0  # valid shell


def test_initramfs_is_cached_and_rebuilt_when_missing(tmp_path):
    mods = _fake_modules(tmp_path)
    busybox = tmp_path / "busybox"
    busybox.write_bytes(b"\x7fELF")
    cache = tmp_path / "cache"
    path, built = initramfs.ensure(mods, busybox, cache)
    assert built and mods.version in path.name
    assert initramfs.ensure(mods, busybox, cache) == (path, False)
    path.unlink()
    assert initramfs.ensure(mods, busybox, cache) == (path, True)


# --- kernel (PVH vmlinux) ----------------------------------------------------------


def test_vmlinux_is_found_inside_a_bzimage_and_its_pvh_note_detected():
    # An ELF note: namesz=4, descsz=4, type=18 (XEN_ELFNOTE_PHYS32_ENTRY), "Xen\0", desc.
    note = (4).to_bytes(4, "little") + (4).to_bytes(4, "little") + (18).to_bytes(4, "little") + b"Xen\x00" + b"\0" * 4
    elf = b"\x7fELF" + b"\0" * 60 + note + b"code" * 100
    bzimage = b"MZ setup code \xfd7zXZ\x00 not a stream " + lzma.compress(elf) + b"\0" * 64
    got = kernel.extract_vmlinux(bzimage)
    assert got == elf and kernel.has_pvh_note(got)
    assert not kernel.has_pvh_note(b"\x7fELF" + b"\0" * 200)
    with pytest.raises(VmError):
        kernel.extract_vmlinux(b"MZ no payload")


# --- guest stage 2 -----------------------------------------------------------------


def test_guest_environment_passes_essentials_only():
    host = {"PATH": "/p", "HOME": "/h", "PYTHONPATH": "/pp", "LC_ALL": "C.UTF-8", "HIL_X": "1",
            "AWS_SECRET_ACCESS_KEY": "s", "SSH_AUTH_SOCK": "/s", "OTHER": "o"}
    env = guest.guest_environment(host, ["OTHER", "NEW=v=1"])
    assert env == {"PATH": "/p", "HOME": "/h", "PYTHONPATH": "/pp", "LC_ALL": "C.UTF-8", "HIL_X": "1",
                   "OTHER": "o", "NEW": "v=1", "HIL_VM": "1", "TMPDIR": guest.GUEST_TMPDIR}
    with pytest.raises(ValueError):
        guest.guest_environment(host, ["1BAD"])


def test_stage2_script_is_valid_shell_and_quotes_the_command(tmp_path):
    script = guest.stage2_script(
        command=["python3", "-c", "print('a b; $HOME')"], cwd="/dir with space", env={"X": "it's"},
        token="T0K", ip_batch_file=tmp_path / "ip.batch",
    )
    assert subprocess.run(["sh", "-n", "-c", script]).returncode == 0
    assert """python3 -c 'print('"'"'a b; $HOME'"'"')'""" in script
    assert "cd '/dir with space'" in script and """export X='it'"'"'s'""" in script
    # The token closes each stream after the command, then EXIT carries its status.
    body = script[script.index("python3 -c"):]
    assert body.index("T0K") < body.index("EXIT $rc")


def test_ip_batch_creates_each_vcan_with_the_can_or_canfd_mtu():
    assert guest.ip_batch(["vcan0", "vcan1"]).splitlines() == [
        "link set dev lo up",
        "link add dev vcan0 type vcan", "link set dev vcan0 mtu 16 up",
        "link add dev vcan1 type vcan", "link set dev vcan1 mtu 16 up",
    ]
    assert "link set dev vcan0 mtu 72 up" in guest.ip_batch(["vcan0"], vcan_fd=True)


# --- qemu command line -------------------------------------------------------------


def _cfg(tmp_path: Path, **kw) -> qemu.VmConfig:
    socks = {name: tmp_path / f"{name}.sock" for name in initramfs.PORTS}
    return qemu.VmConfig(kernel=tmp_path / "vmlinux", initramfs=tmp_path / "i.cpio", stage2=tmp_path / "s.sh",
                         console_log=tmp_path / "c.log", sockets=socks, **kw)


def test_qemu_command_line_exports_root_over_9p_and_wires_three_ports(tmp_path):
    argv = qemu.command(_cfg(tmp_path, cache="mmap"))
    joined = " ".join(argv)
    assert argv[0] == "qemu-system-x86_64"
    assert "-accel tcg,thread=multi" in joined and "-cpu max" in joined and "-no-reboot" in joined
    assert "local,id=fsroot,path=/,security_model=passthrough,multidevs=remap" in joined
    assert f"mount_tag={initramfs.MOUNT_TAG}" in joined
    for name in initramfs.PORTS:
        assert f"name={name}" in joined
    append = argv[argv.index("-append") + 1]
    assert "hil.cache=mmap" in append and f"hil.stage2={tmp_path / 's.sh'}" in append and "panic=-1" in append
    assert "-accel kvm" in " ".join(qemu.command(_cfg(tmp_path, accel="kvm")))


def test_kvm_is_not_tried_without_vtx_or_amdv_flags(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor : 0\nflags : fpu sse sse2 hypervisor\n")
    assert not qemu.kvm_usable(cpuinfo=str(cpuinfo))
    cpuinfo.write_text("flags : fpu vmx\n")
    assert qemu.cpu_has_virtualization(str(cpuinfo))
    assert not qemu.kvm_usable(dev=str(tmp_path / "no-kvm"), cpuinfo=str(cpuinfo))
    # A remembered hang sends "auto" straight to TCG.
    (tmp_path / f"kvm-hangs-{os.uname().release}").touch()
    assert cli.resolve_accel("auto", tmp_path) == "tcg"
    assert cli.resolve_accel("kvm", tmp_path) == "kvm"


# --- runner against a fake qemu ----------------------------------------------------

FAKE_QEMU = textwrap.dedent("""
    import os, socket, sys, time
    control, out, err, token, mode, pidfile = sys.argv[1:7]
    open(pidfile, "w").write(str(os.getpid()))
    def conn(p):
        s = socket.socket(socket.AF_UNIX); s.connect(p); return s
    c, o, e = conn(control), conn(out), conn(err)
    c.sendall(b"INIT 1.0\\n" if mode == "noboot" else b"INIT 1.0\\nBOOTED 1.5\\n")
    if mode in ("hang", "noboot"):
        time.sleep(60)
    if mode == "crash":
        sys.exit(3)
    c.sendall(b"READY 1.6\\n")
    for i in range(50):                       # many small writes, token split across them
        o.sendall(b"line %d\\n" % i)
    o.sendall(token.encode()[:5]); time.sleep(0.01); o.sendall(token.encode()[5:])
    e.sendall(b"warn\\n" + token.encode())
    c.sendall(b"EXIT 7 2.0\\n")
    time.sleep(0.2)
""")


def _fake_run(tmp_path: Path, mode: str, **kw) -> tuple[runner.Outcome, bytes, bytes, int]:
    socks = {name: tmp_path / f"{name.split('.')[1]}.sock" for name in initramfs.PORTS}
    token = uuid.uuid4().hex
    script = tmp_path / "fake_qemu.py"
    script.write_text(FAKE_QEMU)
    pidfile = tmp_path / "pid"
    argv = [sys.executable, str(script), str(socks["hil.control"]), str(socks["hil.stdout"]),
            str(socks["hil.stderr"]), token, mode, str(pidfile)]
    out_r, out_w = os.pipe()
    err_r, err_w = os.pipe()
    try:
        outcome = runner.run(argv, sockets=socks, token=token, stdout_fd=out_w, stderr_fd=err_w,
                             timeout_s=kw.get("timeout_s", 30), boot_timeout_s=kw.get("boot_timeout_s", 30))
    finally:
        os.close(out_w)
        os.close(err_w)
    with os.fdopen(out_r, "rb") as f:
        out = f.read()
    with os.fdopen(err_r, "rb") as f:
        err = f.read()
    return outcome, out, err, int(pidfile.read_text())


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_runner_relays_both_streams_exactly_and_returns_the_exit_status(tmp_path):
    outcome, out, err, pid = _fake_run(tmp_path, "ok")
    assert outcome.status == 7 and outcome.reason == ""
    assert out == b"".join(b"line %d\n" % i for i in range(50))  # token stripped, nothing lost
    assert err == b"warn\n"
    assert outcome.guest_uptime["BOOTED"] == 1.5
    assert [e for e in ("INIT", "BOOTED", "READY", "EXIT") if e in outcome.events] == ["INIT", "BOOTED", "READY", "EXIT"]
    assert _gone(pid)


def test_runner_timeout_kills_qemu_and_returns_124(tmp_path):
    t = time.monotonic()
    outcome, _, _, pid = _fake_run(tmp_path, "hang", timeout_s=1.0)
    assert outcome.status == EXIT_TIMEOUT and "timed out" in outcome.reason
    # Killed long before the fake's 60 s sleep ends (1 s timeout + <= 3 s SIGTERM grace).
    assert time.monotonic() - t < 30
    assert _gone(pid)


def test_runner_reports_a_guest_that_never_boots(tmp_path):
    outcome, _, _, pid = _fake_run(tmp_path, "noboot", boot_timeout_s=1.0, timeout_s=60)
    # INIT but no BOOTED: a boot hang (what sends an auto KVM run back to TCG).
    assert outcome.status == EXIT_VM_FAILED and outcome.boot_hung and "did not boot" in outcome.reason
    assert _gone(pid)


def test_runner_hang_after_boot_is_a_timeout_not_a_boot_hang(tmp_path):
    outcome, _, _, pid = _fake_run(tmp_path, "hang", boot_timeout_s=0.5, timeout_s=1.5)
    assert outcome.status == EXIT_TIMEOUT and not outcome.boot_hung
    assert _gone(pid)


def test_runner_reports_qemu_dying_before_exit(tmp_path):
    outcome, _, _, pid = _fake_run(tmp_path, "crash")
    assert outcome.status == EXIT_VM_FAILED and "qemu exited" in outcome.reason


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=300), cuts=st.lists(st.integers(0, 340), max_size=8))
def test_token_is_stripped_however_the_stream_is_chunked(data, cuts):
    token = b"0123456789abcdef"
    r, w = os.pipe()
    stream = runner._Stream(w, token)
    whole = data + token
    bounds = sorted({0, len(whole), *[c for c in cuts if c <= len(whole)]})
    for a, b in zip(bounds, bounds[1:]):
        stream.feed(whole[a:b])
    stream.close()
    os.close(w)
    with os.fdopen(r, "rb") as f:
        assert f.read() == data
    assert stream.done


# --- vcan-up / vcan-down on this host ----------------------------------------------


def _run(script: str, *args: str, env: dict[str, str] | None = None, user: str | None = None):
    cmd = [str(RIG / script), *args]
    if user:
        cmd = ["su", user, "-s", "/bin/bash", "-c", " ".join(cmd)]
    return subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, timeout=60)


def _host_has_vcan() -> bool:
    if Path("/sys/module/vcan").exists():
        return True
    modprobe = shutil.which("modprobe") or "/sbin/modprobe"
    return os.path.exists(modprobe) and subprocess.run([modprobe, "-n", "vcan"], capture_output=True).returncode == 0


def test_vcan_scripts_usage_errors():
    for script in ("vcan-up", "vcan-down"):
        r = _run(script, "--bogus")
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
        assert _run(script, "--names", "has space").returncode == 2


def test_vcan_up_names_iproute2_when_ip_is_missing(tmp_path):
    # A PATH with the tools the script needs except ip.
    for tool in ("bash", "uname", "id", "awk", "grep", "sed", "head", "modprobe"):
        found = shutil.which(tool, path=os.environ["PATH"] + ":/usr/sbin:/sbin")
        if found:
            (tmp_path / tool).symlink_to(found)
    r = _run("vcan-up", env={"PATH": str(tmp_path)})
    assert r.returncode == 3 and "iproute2" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_vcan_up_on_this_host_either_works_idempotently_or_names_the_missing_module():
    if os.geteuid() != 0:
        pytest.skip("needs root to create interfaces (CI runs as root)")
    names = "vcantest0"
    if _host_has_vcan():
        assert _run("vcan-up", "--names", names).returncode == 0
        again = _run("vcan-up", "--names", names)
        assert again.returncode == 0 and "already up" in again.stdout
        assert _run("vcan-down", "--names", names).returncode == 0
        assert "no vcantest0" in _run("vcan-down", "--names", names).stdout
    else:
        r = _run("vcan-up", "--names", names)
        assert r.returncode == 5, r.stderr
        assert "no vcan module" in r.stderr and "rig/vm" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_vcan_up_without_privileges_says_so():
    if os.geteuid() != 0 or not shutil.which("su"):
        pytest.skip("needs root to switch to an unprivileged user (CI runs as root)")
    # The unprivileged user runs a copy the user can read: a checkout may sit in a 0700 folder (CI's
    # and pytest's temporary folders are), which is not what this test is about.
    folder = Path(tempfile.mkdtemp(prefix="hil-vcan-up-"))
    try:
        folder.chmod(0o755)
        script = folder / "vcan-up"
        shutil.copy2(RIG / "vcan-up", script)
        script.chmod(0o755)
        cmd = ["su", "nobody", "-s", "/bin/bash", "-c", f"{script} --names vcantest9"]
        r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    assert r.returncode == 4 and "CAP_NET_ADMIN" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r


def test_vcan_down_with_nothing_to_remove_is_a_no_op():
    r = _run("vcan-down", "--names", "vcanabsent7")
    assert r.returncode == 0 and "no vcanabsent7 to remove" in r.stdout


# --- the real VM -------------------------------------------------------------------


@pytest.fixture(scope="module")
def vm_ready():
    """The VM's packages and initramfs, installed/built here when root (as CI is)."""
    check = _rig_vm("--check")
    if check.returncode != 0 and not prereq.can_install():
        pytest.skip("VM prerequisites missing and not installable (needs root and apt-get): "
                    + check.stdout.strip().splitlines()[-1])
    setup = _rig_vm("--setup", timeout=1200)
    assert setup.returncode == 0, setup.stderr


GUEST_CHECK = textwrap.dedent("""
    import json, os, sys, time
    import can
    result = {"cwd": os.getcwd(), "hil_vm": os.environ.get("HIL_VM"), "marker": os.environ.get("HIL_TEST_MARKER")}
    result["vcan0_type"] = open("/sys/class/net/vcan0/type").read().strip()
    result["vcan1_type"] = open("/sys/class/net/vcan1/type").read().strip()
    with can.Bus(interface="socketcan", channel="vcan0") as tx, can.Bus(interface="socketcan", channel="vcan0") as rx:
        sent = can.Message(arbitration_id=0x1A5, data=bytes(range(8)), is_extended_id=False)
        before = time.time()
        tx.send(sent)
        got = rx.recv(timeout=10.0)
        after = time.time()
    result["got"] = None if got is None else [got.arbitration_id, list(got.data), got.channel]
    result["stamp_in_window"] = got is not None and before - 1e-6 <= got.timestamp <= after + 1e-6
    print(json.dumps(result))
    print("to stderr", file=sys.stderr)
    sys.exit(7)
""")


@pytest.mark.vm
def test_vm_has_real_vcan_and_relays_a_frame_output_and_status(vm_ready, tmp_path):
    script = tmp_path / "guest_check.py"  # the guest sees the host's /, so tmp_path too
    script.write_text(GUEST_CHECK)
    marker = uuid.uuid4().hex
    r = _rig_vm("--timeout", "600", "--env", f"HIL_TEST_MARKER={marker}", "--", sys.executable, str(script),
                timeout=700, cwd=tmp_path)
    assert r.returncode == 7, r.stderr  # the command's own status, not 0/125
    result = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.stderr.startswith("to stderr")  # stderr kept apart from stdout
    assert result["cwd"] == str(tmp_path) and result["hil_vm"] == "1" and result["marker"] == marker
    assert result["vcan0_type"] == result["vcan1_type"] == "280"  # ARPHRD_CAN: real SocketCAN devices
    assert result["got"] == [0x1A5, list(range(8)), "vcan0"]
    # SO_TIMESTAMP(NS) is stamped by the kernel on receive, so it lies between
    # send and recv on the same CLOCK_REALTIME (1 us slack for truncation).
    assert result["stamp_in_window"]


@pytest.mark.vm
def test_vm_propagates_a_failing_command(vm_ready):
    r = _rig_vm("--timeout", "300", "--", "false", timeout=400)
    assert r.returncode == 1, r.stderr


@pytest.mark.vm
def test_vm_vcan_scripts_are_idempotent_on_a_kernel_with_can(vm_ready):
    cmd = ("rig/vcan-up && rig/vcan-down --names vcan1 && ! ip link show vcan1 2>/dev/null"
           " && rig/vcan-up --names vcan1 --fd && ip link show vcan1 | grep -q 'mtu 72'"
           " && rig/vcan-down && rig/vcan-down && rig/vcan-up && echo ALL-OK")
    r = _rig_vm("--timeout", "300", "--", "bash", "-c", cmd, timeout=400)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "vcan-up: vcan0 vcan1 already up" and lines[-1] == "ALL-OK"


@pytest.mark.vm
def test_vm_timeout_kills_qemu(vm_ready):
    tag = uuid.uuid4().hex
    t = time.monotonic()
    r = _rig_vm("--timeout", "10", "--kernel-arg", f"hil.test={tag}", "--", "sleep", "600", timeout=120)
    assert r.returncode == EXIT_TIMEOUT and "timed out after 10 s" in r.stderr
    assert time.monotonic() - t < 120
    leftovers = [p for p in Path("/proc").iterdir() if p.name.isdigit() and tag.encode() in _cmdline(p)]
    assert leftovers == []


def _cmdline(proc: Path) -> bytes:
    try:
        return (proc / "cmdline").read_bytes()
    except OSError:
        return b""


@pytest.mark.vm
def test_real_kernel_has_every_module_the_guest_loads(vm_ready):
    report = prereq.check()
    mods = initramfs.KernelModules.load(report.kernel_version)
    names = {initramfs._module_name(p) for p in mods.load_order()}
    assert {"virtio_console", "9pnet_virtio", "9p", "can_raw", "vcan"} <= names | set(mods.builtin)
