"""Pieces every codec in `protocol/` shares."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DecoderStats:
    """What a streaming decoder did with the bytes it was fed.

    Decoders never raise on wire input; they count instead.
    """

    messages: int = 0        # messages decoded and yielded
    rejected: int = 0        # frames found but refused (bad checksum, malformed, too long)
    skipped_bytes: int = 0   # bytes discarded while hunting for the next frame
