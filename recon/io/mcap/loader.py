"""Decoding the frames of an MCAP sequence lazily: each frame's two messages, read where the index says.

``TopicStream`` holds where each frame's message lies on one topic; ``McapFrameLoader`` fetches and
decodes frame i's colour and depth messages only (via ``recon.io.mcap.fetch.MessageFetcher``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import InputError
from recon.io.mcap.fetch import MessageFetcher


@dataclass
class TopicStream:
    """Where each frame's message on one topic lies (arrays (N,) in frame order) and how to decode it."""

    topic: str
    kind: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes = field(repr=False)
    message_encoding: str
    file: np.ndarray
    chunk: np.ndarray
    offset: np.ndarray
    length: np.ndarray
    log_time: np.ndarray


class McapFrameLoader:
    """Decodes frame i: colour (H, W, 3) uint8 RGB and depth (H, W) float32 metres (0 = invalid).

    Reads only frame i's two messages (via ``MessageFetcher``). Picklable: decoders and file handles are
    recreated in each process.
    """

    def __init__(
        self,
        path: Path,
        files: tuple[str, ...],
        color: TopicStream,
        depth: TopicStream,
        depth_scale: float,
        size: tuple[int, int],
    ) -> None:
        self.path = Path(path)
        self.color, self.depth = color, depth
        self.depth_scale = float(depth_scale)
        self.size = tuple(size)
        self.fetcher = MessageFetcher(files)
        self._decoders: dict[str, Callable[[bytes], Any]] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_decoders"] = {}
        return state

    def __call__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        from recon.io.mcap.messages import color_pixels, depth_metres

        color = self._decode(self.color, i, color_pixels)
        depth = self._decode(self.depth, i, lambda image: depth_metres(image, self.depth_scale))
        return color, depth

    def _decode(self, stream: TopicStream, i: int, convert: Callable[[Any], np.ndarray]) -> np.ndarray:
        from recon.io.mcap.messages import make_decoder, normalise

        where = f"{stream.topic}: the message logged at {int(stream.log_time[i])} ns"
        try:
            payload = self.fetcher.fetch(
                int(stream.file[i]), int(stream.chunk[i]), int(stream.offset[i]), int(stream.length[i])
            )
        except (OSError, ValueError) as exc:
            raise InputError(self.path, f"{where} cannot be read ({exc}); has the file changed?") from None
        decoder = self._decoders.get(stream.topic)
        if decoder is None:
            decoder = make_decoder(
                stream.schema_name, stream.schema_encoding, stream.schema_data, stream.message_encoding
            )
            self._decoders[stream.topic] = decoder
        try:
            pixels = convert(normalise(stream.kind, decoder(payload)))
        except Exception as exc:  # CDR/protobuf/JSON/OpenCV decoding raise many kinds
            raise InputError(self.path, f"{where} does not decode ({exc})") from None
        if (pixels.shape[1], pixels.shape[0]) != self.size:
            raise InputError(
                self.path,
                f"{where} is {pixels.shape[1]}x{pixels.shape[0]}, expected {self.size[0]}x{self.size[1]}",
            )
        return pixels
