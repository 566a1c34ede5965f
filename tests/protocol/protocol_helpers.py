"""Helpers of the protocol tests (imported by them): the vectors file and an independent CRC."""

from __future__ import annotations

import json
from pathlib import Path

VECTORS_PATH = Path(__file__).resolve().parents[2] / "protocol" / "serial" / "vectors.json"


def load_vectors() -> dict:
    return json.loads(VECTORS_PATH.read_text())


def crc16_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE bit by bit, independent of softtwin.serial.protocol."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc
