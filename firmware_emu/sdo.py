"""A sans-IO CiA 301 SDO server: expedited and segmented upload and download.

`SdoServer.request(data)` takes the data of one request frame (client to server, 0x600 + node id)
and returns the data of the response frame (0x580 + node id), or None when CiA 301 wants no answer
(an abort from the client, a frame that is not 8 bytes long). It keeps the state of one transfer and
nothing else: no thread, no clock. A transfer the client leaves half done is dropped by its next
initiate request (the client owns the SDO timeout; CiA 301 leaves the server's to the device).

Object access goes through an `ObjectAccess` (the joint's object dictionary): `find(index,
subindex)` returns the object or raises `SdoAbort`, `read` returns its bytes, `write` takes them,
checking length, range and the device state, raising `SdoAbort` with the code CiA 301 gives.

Block transfer is not offered: a block request is answered with abort 0x05040001 (command specifier
not valid), which clients such as the `canopen` package take as "use a normal transfer".
"""

from __future__ import annotations

import struct
from typing import Protocol

# abort codes (CiA 301, 7.2.4.3.17)
ABORT_TOGGLE = 0x05030000
ABORT_COMMAND = 0x05040001
ABORT_OUT_OF_MEMORY = 0x05040005
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_WRITE_ONLY = 0x06010001  # read of a write-only object
ABORT_READ_ONLY = 0x06010002  # write of a read-only object
ABORT_NO_OBJECT = 0x06020000
ABORT_CANNOT_MAP = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_PARAMETER_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_LENGTH_HIGH = 0x06070012
ABORT_LENGTH_LOW = 0x06070013
ABORT_NO_SUBINDEX = 0x06090011
ABORT_INVALID_VALUE = 0x06090030
ABORT_VALUE_HIGH = 0x06090031
ABORT_VALUE_LOW = 0x06090032
ABORT_GENERAL = 0x08000000
ABORT_DEVICE_STATE = 0x08000022

MAX_SEGMENTED = 1024  # bytes a segmented download may carry (no object here is longer)

_HEADER = struct.Struct("<BHB")


class SdoAbort(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


class ObjectAccess(Protocol):
    def find(self, index: int, subindex: int): ...
    def read(self, obj) -> bytes: ...
    def write(self, obj, data: bytes) -> None: ...


def abort_frame(index: int, subindex: int, code: int) -> bytes:
    return _HEADER.pack(0x80, index, subindex) + struct.pack("<L", code)


class SdoServer:
    def __init__(self, access: ObjectAccess) -> None:
        self.access = access
        self._reset()
        self.aborts = 0  # aborts sent

    def _reset(self) -> None:
        self._mode: str | None = None  # "upload" or "download" while a segmented transfer runs
        self._index = self._subindex = 0
        self._obj = None
        self._buffer = bytearray()
        self._size: int | None = None
        self._toggle = 0

    def request(self, data: bytes) -> bytes | None:
        if len(data) != 8:  # SDO frames are 8 bytes (CiA 301 7.2.4.3): others are not SDO requests
            return None
        ccs = data[0] >> 5
        if ccs == 4:  # abort from the client: the transfer ends, nothing is answered
            self._reset()
            return None
        if ccs in (1, 2):
            self._reset()
            _, self._index, self._subindex = _HEADER.unpack_from(data)
        try:
            if ccs == 1:
                return self._initiate_download(data)
            if ccs == 0:
                return self._download_segment(data)
            if ccs == 2:
                return self._initiate_upload()
            if ccs == 3:
                return self._upload_segment(data)
            raise SdoAbort(ABORT_COMMAND)  # 5, 6 (block transfer), 7
        except SdoAbort as exc:
            index, subindex = self._index, self._subindex
            self._reset()
            self.aborts += 1
            return abort_frame(index, subindex, exc.code)

    def _initiate_download(self, data: bytes) -> bytes:
        obj = self.access.find(self._index, self._subindex)
        if not obj.writable:
            raise SdoAbort(ABORT_READ_ONLY)
        expedited, sized = data[0] & 0x02, data[0] & 0x01
        if expedited:
            size = 4 - ((data[0] >> 2) & 0x03) if sized else 4
            self.access.write(obj, bytes(data[4:4 + size]))
        else:
            self._size = struct.unpack_from("<L", data, 4)[0] if sized else None
            if self._size is not None and self._size > MAX_SEGMENTED:
                raise SdoAbort(ABORT_OUT_OF_MEMORY)
            self._mode, self._obj, self._toggle = "download", obj, 0
        return _HEADER.pack(0x60, self._index, self._subindex) + bytes(4)

    def _download_segment(self, data: bytes) -> bytes:
        if self._mode != "download":
            raise SdoAbort(ABORT_COMMAND)
        toggle = data[0] & 0x10
        if toggle != self._toggle:
            raise SdoAbort(ABORT_TOGGLE)
        self._buffer += data[1:8 - ((data[0] >> 1) & 0x07)]
        if len(self._buffer) > MAX_SEGMENTED:
            raise SdoAbort(ABORT_OUT_OF_MEMORY)
        if data[0] & 0x01:  # last segment
            if self._size is not None and len(self._buffer) != self._size:
                raise SdoAbort(ABORT_LENGTH)
            obj, buffer = self._obj, bytes(self._buffer)
            self._reset()
            self.access.write(obj, buffer)
        else:
            self._toggle ^= 0x10
        return bytes([0x20 | toggle]) + bytes(7)

    def _initiate_upload(self) -> bytes:
        obj = self.access.find(self._index, self._subindex)
        if not obj.readable:
            raise SdoAbort(ABORT_WRITE_ONLY)
        value = self.access.read(obj)
        header = _HEADER.pack
        if 0 < len(value) <= 4:
            return header(0x43 | ((4 - len(value)) << 2), self._index, self._subindex) + value.ljust(4, b"\0")
        self._mode, self._buffer, self._toggle = "upload", bytearray(value), 0
        return header(0x41, self._index, self._subindex) + struct.pack("<L", len(value))

    def _upload_segment(self, data: bytes) -> bytes:
        if self._mode != "upload":
            raise SdoAbort(ABORT_COMMAND)
        toggle = data[0] & 0x10
        if toggle != self._toggle:
            raise SdoAbort(ABORT_TOGGLE)
        chunk = bytes(self._buffer[:7])
        del self._buffer[:7]
        last = not self._buffer
        command = toggle | ((7 - len(chunk)) << 1) | (0x01 if last else 0)
        if last:
            self._reset()
        else:
            self._toggle ^= 0x10
        return bytes([command]) + chunk.ljust(7, b"\0")
