"""Decoding a batch's camera frames after it reaches its device (``DrivingDataModule(decode_device=...)``).

By default frames decode in the DataLoader's workers. At the paper's 480x960 a JPEG frame takes 2-5 ms of a
CPU core to decode, and a GPU consumes hundreds a second (docs/storage.md): a machine short of cores can let the
frames travel encoded and decode them on the GPU with nvJPEG, through torchvision's ``decode_jpeg``, once the
batch is on the device (Lightning's ``on_after_batch_transfer``). ``cpu`` runs the same path with the
dataset's own codec, so the plumbing is tested on machines without a GPU.
"""

from __future__ import annotations

import numpy as np
import torch

from redlight.data.codecs import FrameCodec, FrameDecodeError
from redlight.errors import ConfigError

ENCODED = {"images_encoded": "images", "images_swapped_encoded": "images_swapped"}


def decode_batch_frames(batch: dict, device: str, image_shape: tuple[int, ...], codec: FrameCodec) -> dict:
    """Replace ``images_encoded`` (B lists of 5 bytes) by ``images`` (B, 5, 3, H, W) uint8 on ``device``, and
    likewise ``images_swapped_encoded``. ``codec``: the dataset's (nvJPEG takes JPEG only)."""
    _, _, height, width = image_shape
    on = next((v.device for v in batch.values() if isinstance(v, torch.Tensor)), torch.device("cpu"))
    for encoded, name in ENCODED.items():
        if encoded not in batch:
            continue
        frames = [data for sample in batch.pop(encoded) for data in sample]
        if device == "cpu":
            images = np.empty((len(frames), 3, height, width), np.uint8)
            for k, data in enumerate(frames):
                try:
                    codec.decode(data, height, width, out=images[k])
                except FrameDecodeError as err:
                    sample_id = batch["sample_id"][k // 5]
                    raise ConfigError(f"sample {sample_id!r}, {name}[{k % 5}]: corrupt or truncated frame "
                                      f"({err})") from err
            images = torch.from_numpy(images).to(on)  # decoded on the CPU, then where the batch is
        else:
            images = torch.stack(_nvjpeg(frames, device))
        batch[name] = images.reshape(-1, 5, 3, height, width)
    return batch


def _nvjpeg(frames: list[bytes], device: str) -> list[torch.Tensor]:
    try:
        from torchvision.io import decode_jpeg
    except ImportError as err:
        raise ConfigError(f"data.init_args.decode_device={device!r} needs torchvision (its decode_jpeg runs "
                          f"nvJPEG): pip install torchvision matching your torch ({err})") from err
    data = [torch.frombuffer(bytearray(d), dtype=torch.uint8) for d in frames]
    return decode_jpeg(data, device=device)
