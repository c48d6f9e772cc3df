# The compiled MAVLink frame scan (firmware_bridge/csrc/framing_native.c).
from typing import Any

class Scanner:
    crc_bytes: int
    candidates: int
    def __init__(self, crc_extra: bytes, max_len: bytes, frame_type: type) -> None: ...
    def scan(
        self, buf: bytes | bytearray, final: bool, work_factor: int, /
    ) -> tuple[list[Any], int, int, int, int, bool]: ...
