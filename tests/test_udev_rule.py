"""The camera's udev rule (systemd/99-rigd-camera.rules) is well formed and matches what
the driver looks for.

udev skips a line it cannot parse with only a log message, so a typo would leave the
daemon without access to the camera and nothing in CI would say so. `udevadm verify`
(systemd >= 254) checks the syntax where it exists; this machine's systemd 252 has none,
so the rules are parsed here against udev's documented keys and operators (udev(7)), and
their values are checked against the driver's constants and the service's group.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from drivers.camera.u3v.descriptors import DEVICE_CLASS, VENDOR_POINT_GREY

ROOT = Path(__file__).resolve().parents[1]
RULES = ROOT / "systemd" / "99-rigd-camera.rules"

# udev(7): keys that only match, keys that only assign, keys that do either
_MATCH_ONLY = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "SUBSYSTEM", "SUBSYSTEMS", "DRIVER",
               "DRIVERS", "ATTRS", "TAGS", "CONST", "TEST", "PROGRAM", "RESULT"}
_ASSIGN_ONLY = {"OWNER", "GROUP", "MODE", "SECLABEL", "RUN", "LABEL", "GOTO", "IMPORT",
                "OPTIONS", "WAIT_FOR"}
_EITHER = {"NAME", "SYMLINK", "ATTR", "ENV", "TAG", "SYSCTL"}
_WITH_ARGUMENT = {"ATTR", "ATTRS", "ENV", "SYSCTL", "TEST", "IMPORT", "RUN", "SECLABEL", "CONST"}
_TOKEN = re.compile(r'(?P<key>[A-Z_]+)(?:\{(?P<arg>[^}]+)\})?(?P<op>==|!=|\+=|-=|:=|=)'
                    r'"(?P<value>[^"]*)"')


def _rules(text: str) -> list[list[tuple[str, str | None, str, str]]]:
    """Each rule as its (key, argument, operator, value) tokens; AssertionError naming the
    line on anything udev would not parse."""
    rules = []
    logical = text.replace("\\\n", "")
    for number, line in enumerate(logical.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tokens = []
        pos = 0
        while pos < len(line):
            m = _TOKEN.match(line, pos)
            assert m, f"{RULES.name} line {number}: cannot parse at {line[pos:pos + 30]!r}"
            key, arg, op, value = m.group("key", "arg", "op", "value")
            where = f"{RULES.name} line {number}: {key}"
            assert key in _MATCH_ONLY | _ASSIGN_ONLY | _EITHER, f"{where}: unknown key"
            if op in ("==", "!="):
                assert key not in _ASSIGN_ONLY, f"{where}: an assignment key used as a match"
            else:
                assert key not in _MATCH_ONLY, f"{where}: a match key used as an assignment"
            assert (arg is not None) == (key in _WITH_ARGUMENT) or key in ("RUN", "IMPORT"), \
                f"{where}: {'needs' if arg is None else 'takes no'} {{argument}}"
            tokens.append((key, arg, op, value))
            pos = m.end()
            if pos < len(line):
                assert line[pos:pos + 2] == ", ", f"{where}: tokens are separated by ', '"
                pos += 2
        assert any(op in ("==", "!=") for _, _, op, _ in tokens), \
            f"{RULES.name} line {number}: a rule without a match applies to every device"
        rules.append(tokens)
    return rules


def test_every_rule_parses_with_known_keys_and_operators() -> None:
    rules = _rules(RULES.read_text())
    assert len(rules) == 3


@pytest.mark.parametrize("broken, why", [
    ('SUBSYSTEM="usb", MODE="0660"', "match key used as an assignment"),
    ('SUBSYSTEM=="usb", GROUP=="rigd"', "assignment key used as a match"),
    ('SUBSYSTEM=="usb", ATTR{idVendor}=="1e10" MODE="0660"', "separated by"),
    ('SUBSYTEM=="usb", MODE="0660"', "unknown key"),
    ('SUBSYSTEM=="usb", ATTR=="1e10"', "needs {argument}"),
    ('MODE="0660"', "without a match"),
])
def test_the_parser_catches_what_udev_would_skip(broken: str, why: str) -> None:
    with pytest.raises(AssertionError, match=re.escape(why.split(" used")[0])):
        _rules(broken + "\n")


def _values(tokens: list[tuple[str, str | None, str, str]]) -> dict[str, str]:
    """KEY or KEY{arg} -> value; a match's name is followed by its `==`."""
    return {(key if arg is None else f"{key}{{{arg}}}") + ("==" if op == "==" else ""): value
            for key, arg, op, value in tokens}


def test_rules_grant_the_services_group_the_devices_the_driver_opens() -> None:
    by_class, by_vendor, usbfs = (_values(t) for t in _rules(RULES.read_text()))
    # any USB3 Vision device, by the class triple the driver's discovery requires
    assert tuple(int(by_class[f"ATTR{{{k}}}=="], 16) for k in
                 ("bDeviceClass", "bDeviceSubClass", "bDeviceProtocol")) == DEVICE_CLASS
    # Point Grey / FLIR by vendor (old firmware enumerates otherwise; `rigd devices` says so)
    assert int(by_vendor["ATTR{idVendor}=="], 16) == VENDOR_POINT_GREY
    unit = (ROOT / "systemd" / "rigd.service").read_text()
    group = re.search(r"^Group=(\S+)$", unit, re.M)
    assert group is not None
    for rule in (by_class, by_vendor):
        assert rule["SUBSYSTEM=="] == "usb" and rule["ENV{DEVTYPE}=="] == "usb_device"
        assert rule["GROUP"] == group.group(1)  # the daemon's group: no root needed
        mode = int(rule["MODE"], 8)
        assert mode & 0o060 == 0o060 and mode & 0o007 == 0  # group rw, others nothing
    # the usbfs memory raise runs an absolute program (udev has no PATH) on add only
    assert usbfs["ACTION=="] == "add" and int(usbfs["ATTR{idVendor}=="], 16) == VENDOR_POINT_GREY
    program = usbfs["RUN{program}"] if "RUN{program}" in usbfs else usbfs["RUN"]
    assert program.startswith("/") and "usbfs_memory_mb" in program


UDEVADM = shutil.which("udevadm")


@pytest.mark.skipif(UDEVADM is None, reason="udevadm not installed (Debian package `udev`)")
def test_udevadm_verify_where_it_exists() -> None:
    assert UDEVADM is not None
    help_text = subprocess.run([UDEVADM, "--help"], capture_output=True, text=True,
                               timeout=30, check=False).stdout
    if "verify" not in help_text:
        pytest.skip("this udevadm has no `verify` (systemd < 254): the parse above stands")
    done = subprocess.run([UDEVADM, "verify", str(RULES)], capture_output=True, text=True,
                          timeout=30, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
