"""Camera-frame codecs of the on-disk format: each frame stored once as one encoded image.

A dataset has one codec, recorded in its manifest (``format.frames``):

- ``png``: lossless: the pixels read back are the ones written, so samples, and every result computed from
  them, are those of the raw frames; any image tool opens it;
- ``raw``: lossless too, the frame's (3, H, W) bytes as they are, left to the frames file's zstd pages, which
  compress neighbouring frames of a sequence together: on the synthetic world's rendered frames 217 bytes a
  64x128 frame against PNG's 580, and no per-frame decode at all (docs/storage.md), so the synthetic world's
  default, where the tiny model's step must not wait on its loader;
- ``jpeg``: for real cameras, ``quality`` 1-100 (95 by default) and chroma ``subsampling`` (4:2:0 by default,
  as cameras' own JPEGs; 4:4:4 keeps colour edges sharper for about 30% more bytes), through pillow's
  libjpeg-turbo. On photographs at 480x960, q95 4:2:0 gives 41.6 dB PSNR on average (docs/storage.md).

Frames are (3, H, W) uint8 in the contract (channels first); the codecs take and give that layout. Decoding
happens where a sample is read (``SplitData.sample``), so in the DataLoader's workers; a JPEG dataset may
instead hand the encoded bytes on for decoding on the GPU (``DrivingDataModule(decode_device=...)``).
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from redlight.errors import ConfigError

CODECS = ("png", "jpeg", "raw")
SUBSAMPLING = {"4:4:4": 0, "4:2:0": 2}
"""Chroma subsampling name -> pillow's code."""
DEFAULT_JPEG_QUALITY = 95


class FrameDecodeError(ValueError):
    """Encoded bytes that are not a valid frame of the expected size (the caller names the sample)."""


@dataclass(frozen=True)
class FrameCodec:
    """How a dataset's camera frames are encoded.

    Args:
        name: ``raw`` or ``png`` (lossless), or ``jpeg``.
        quality: JPEG quality, 1-100 (ignored by png).
        subsampling: JPEG chroma subsampling, ``4:2:0`` or ``4:4:4`` (ignored by png).
    """

    name: str = "raw"
    quality: int = DEFAULT_JPEG_QUALITY
    subsampling: str = "4:2:0"

    def __post_init__(self):
        if self.name not in CODECS:
            raise ConfigError(f"image codec {self.name!r}: expected one of {', '.join(CODECS)}")
        if not 1 <= int(self.quality) <= 100:
            raise ConfigError(f"JPEG quality {self.quality}: expected 1-100")
        if self.subsampling not in SUBSAMPLING:
            raise ConfigError(f"JPEG subsampling {self.subsampling!r}: expected one of {', '.join(SUBSAMPLING)}")

    @property
    def page_compression(self) -> str:
        """The frames file's Parquet compression: zstd where the codec leaves compressing to it."""
        return "zstd" if self.name == "raw" else "none"

    @classmethod
    def from_manifest(cls, record: dict | None) -> FrameCodec:
        record = dict(record or {})
        return cls(record.get("codec", "raw"), int(record.get("quality") or DEFAULT_JPEG_QUALITY),
                   record.get("subsampling") or "4:2:0")

    def manifest(self) -> dict:
        """The manifest's ``format.frames`` record."""
        jpeg = self.name == "jpeg"
        return {"codec": self.name, "quality": self.quality if jpeg else None,
                "subsampling": self.subsampling if jpeg else None}

    def encode(self, frame: np.ndarray) -> bytes:
        """(3, H, W) uint8 -> bytes."""
        from PIL import Image

        if frame.ndim != 3 or frame.shape[0] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"a frame must be (3, H, W) uint8, got {frame.shape} {frame.dtype}")
        if self.name == "raw":
            return np.ascontiguousarray(frame).tobytes()
        image = Image.fromarray(np.ascontiguousarray(frame.transpose(1, 2, 0)))
        out = io.BytesIO()
        if self.name == "png":
            # Level 1: within a few percent of level 6's size on rendered frames, several times faster to write.
            image.save(out, format="PNG", compress_level=1)
        else:
            image.save(out, format="JPEG", quality=int(self.quality), subsampling=SUBSAMPLING[self.subsampling])
        return out.getvalue()

    def decode(self, data: bytes, height: int, width: int, out: np.ndarray | None = None) -> np.ndarray:
        """bytes -> (3, H, W) uint8, written into ``out`` when given (a sample's five frames decode into one
        array, not five that are then stacked). Raises FrameDecodeError for bytes that are not one (H, W) RGB
        frame."""
        if self.name == "raw":
            if len(data) != 3 * height * width:
                raise FrameDecodeError(f"{len(data)} bytes, expected 3x{height}x{width}")
            frame = np.frombuffer(data, np.uint8).reshape(3, height, width)
            if out is None:
                return frame
            out[...] = frame
            return out
        return decode_frame(data, height, width, out)


def decode_frame(data: bytes, height: int, width: int, out: np.ndarray | None = None) -> np.ndarray:
    """Decode one PNG or JPEG frame (the format is read from its bytes) into (3, H, W) uint8 (``out`` if
    given)."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()
            if image.mode != "RGB":
                raise FrameDecodeError(f"mode {image.mode}, expected RGB")
            array = np.asarray(image)
    except FrameDecodeError:
        raise
    except Exception as err:  # noqa: BLE001 (pillow raises OSError, SyntaxError, ValueError... on bad bytes)
        raise FrameDecodeError(f"{type(err).__name__}: {err}") from err
    if array.shape[:2] != (height, width):
        raise FrameDecodeError(f"decoded {array.shape[0]}x{array.shape[1]}, expected {height}x{width}")
    if out is None:
        return np.ascontiguousarray(array.transpose(2, 0, 1))
    out[...] = array.transpose(2, 0, 1)
    return out


RENDERED = FrameCodec("raw")
"""The codec of rendered frames (the synthetic world, DAgger's rounds): lossless and the fastest to decode."""
