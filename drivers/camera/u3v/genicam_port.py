"""The camera's GenICam description file, and its features through a GenCP port.

The file comes from the first manifest-table entry (plain XML or zip), and is cached on
disk under its model and version so a second open does not read ~100 kB over GenCP
again. `Features` wraps the `genicam` node map with read-back and clear errors.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from genicam import genapi

from drivers.camera.errors import CameraProtocolError
from drivers.camera.u3v.gencp import GenCP

DEFAULT_CACHE_DIR = Path("~/.cache/rigd/genicam")
MAX_XML_BYTES = 16 << 20  # a description file larger than this is not believed


@dataclass(frozen=True, slots=True)
class ManifestEntry:
    version: tuple[int, int, int]  # major, minor, subminor
    schema: int  # 0 plain XML, 1 zip
    address: int
    size: int
    sha1: bytes

    @property
    def version_text(self) -> str:
        return ".".join(str(v) for v in self.version)


def read_manifest(port: GenCP, address: int) -> ManifestEntry:
    count = port.read_u64(address)
    if count < 1:
        raise CameraProtocolError("camera manifest table is empty: no GenICam file")
    raw = port.read(address + 8, 64)
    sub, minor, major, fmt, addr, size = struct.unpack_from("<HBBIQQ", raw)
    schema = (fmt >> 10) & 0x1F
    if schema not in (0, 1) or not 0 < size <= MAX_XML_BYTES:
        raise CameraProtocolError(
            f"camera manifest entry unusable (schema {schema}, size {size} bytes)")
    return ManifestEntry((major, minor, sub), schema, int(addr), int(size), bytes(raw[24:44]))


def _decode(entry: ManifestEntry, data: bytes) -> str:
    if any(entry.sha1) and hashlib.sha1(data).digest() != entry.sha1:
        raise CameraProtocolError("GenICam file read from the camera fails its SHA-1 check")
    if entry.schema == 1:
        try:
            with zipfile.ZipFile(io.BytesIO(data)) as zf:
                names = [n for n in zf.namelist() if n.lower().endswith(".xml")]
                if not names:
                    raise CameraProtocolError("the camera's GenICam zip holds no .xml file")
                data = zf.read(names[0])
        except zipfile.BadZipFile as err:
            raise CameraProtocolError(f"the camera's GenICam zip is corrupt: {err}") from err
    return data.decode("utf-8", "replace")


def cache_path(cache_dir: Path, model: str, entry: ManifestEntry) -> Path:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", model).strip("_") or "camera"
    return cache_dir.expanduser() / f"{safe}-{entry.version_text}.xml"


def load_xml(port: GenCP, manifest_address: int, model: str,
             cache_dir: Path | None = DEFAULT_CACHE_DIR, *,
             use_cache: bool = True) -> tuple[str, bool]:
    """The description file text and whether it came from the cache."""
    entry = read_manifest(port, manifest_address)
    path = cache_path(cache_dir, model, entry) if cache_dir is not None else None
    if use_cache and path is not None and path.is_file():
        try:
            return path.read_text("utf-8"), True
        except OSError:
            pass  # an unreadable cache is just a miss
    xml = _decode(entry, port.read(entry.address, entry.size))
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(xml, "utf-8")
            tmp.replace(path)  # atomic: a concurrent reader never sees half a file
        except OSError:
            pass  # no cache is slower, not wrong
    return xml, False


class GenCPPort(genapi.AbstractPort):
    """The GenApi port "Device" over GenCP. Errors are kept for the caller to re-raise."""

    def __init__(self, gencp: GenCP) -> None:
        super().__init__()
        self._gencp = gencp
        self.last_error: BaseException | None = None

    def read(self, address: int, length: int) -> bytes:
        try:
            return self._gencp.read(int(address), int(length))
        except Exception as err:
            self.last_error = err
            raise

    def write(self, address: int, value: Any) -> None:
        try:
            self._gencp.write(int(address), bytes(value))
        except Exception as err:
            self.last_error = err
            raise

    def get_access_mode(self) -> Any:
        return genapi.EAccessMode.RW


class FeatureError(CameraProtocolError):
    """A GenICam feature is missing, not writable, or refused the value."""


class Features:
    """The camera's features by SFNC name."""

    def __init__(self, xml: str, gencp: GenCP) -> None:
        self.nodemap = genapi.NodeMap()
        try:
            self.nodemap.load_xml_from_string(xml)
        except Exception as err:
            raise CameraProtocolError(f"the camera's GenICam file does not load: {err}") from err
        self.port = GenCPPort(gencp)
        self.nodemap.connect(self.port, "Device")
        self._xml_text = xml

    def _node(self, name: str) -> Any:
        if not self.nodemap.has_node(name):
            raise FeatureError(f"camera has no feature {name!r}")
        return self.nodemap.get_node(name)

    def has(self, name: str) -> bool:
        return bool(self.nodemap.has_node(name))

    def _wrap(self, name: str, action: str, err: Exception) -> BaseException:
        cause = self.port.last_error
        self.port.last_error = None
        if cause is not None:
            return cause  # the transport's own error (disconnect, GenCP status) wins
        return FeatureError(f"camera feature {name}: {action} failed: {err}")

    def get(self, name: str) -> Any:
        try:
            return self._node(name).value
        except FeatureError:
            raise
        except Exception as err:
            raise self._wrap(name, "read", err) from err

    def set(self, name: str, value: Any) -> Any:
        """Write and read back; the device's value is returned (it may round)."""
        try:
            self._node(name).value = value
            return self._node(name).value
        except FeatureError:
            raise
        except Exception as err:
            raise self._wrap(name, f"set to {value!r}", err) from err

    def execute(self, name: str) -> None:
        try:
            self._node(name).execute()
        except FeatureError:
            raise
        except Exception as err:
            raise self._wrap(name, "execute", err) from err

    def entries(self, name: str) -> list[str]:
        """The enumeration entries the camera offers (available ones only)."""
        try:
            return [str(s) for s in self._node(name).symbolics]
        except FeatureError:
            raise
        except Exception as err:
            raise self._wrap(name, "list entries", err) from err

    def chunk_id(self, name: str) -> int | None:
        """The chunk id of a chunk feature (`ChunkTimestamp`), or None if not found.

        Followed in the XML text: feature -> its pValue register -> that register's pPort
        -> the Port's ChunkID (the node map does not expose a port's ChunkID).
        """
        feature = _element(self._xml_text, name)
        reg = _child(feature, "pValue") if feature else None
        register = _element(self._xml_text, reg) if reg else None
        port = _child(register, "pPort") if register else None
        port_el = _element(self._xml_text, port) if port else None
        chunk = _child(port_el, "ChunkID") if port_el else None
        try:
            return int(chunk, 16) if chunk else None
        except ValueError:
            return None

    @classmethod
    def load(cls, xml: str, gencp: GenCP) -> Features:
        return cls(xml, gencp)


def _element(xml: str, name: str) -> str | None:
    """The body of the element whose Name attribute is `name` (first match)."""
    m = re.search(rf'<(\w+)\s+Name="{re.escape(name)}"[^>]*?(?:/>|>(.*?)</\1>)', xml, re.S)
    return None if m is None else (m.group(2) or "")


def _child(body: str, tag: str) -> str | None:
    m = re.search(rf"<{tag}>\s*([^<\s]+)\s*</{tag}>", body)
    return None if m is None else m.group(1)
