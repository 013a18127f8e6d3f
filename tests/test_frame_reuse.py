"""Camera frames shared between samples go through the vision tower once at inference (``reuse_frames``):
the distinct frames by their bytes, the same tokens as running every frame, and training untouched."""

import torch

from redlight.model.encoders import VisionConfig, VisionEncoder, distinct_frames


def test_distinct_frames_known_answer():
    a, b, c = (torch.full((3, 2, 2), v, dtype=torch.uint8) for v in (1, 2, 3))
    near_a = a.clone()
    near_a[0, 0, 0] = 0  # one pixel apart: a different frame
    frames = torch.stack([a, b, a, c, b, near_a])
    first, inverse = distinct_frames(frames)
    assert first.tolist() == [0, 1, 3, 5]
    assert inverse.tolist() == [0, 1, 0, 2, 1, 3]
    assert torch.equal(frames[first][inverse], frames)


def _encoder(reuse: bool) -> VisionEncoder:
    torch.manual_seed(0)
    cfg = VisionConfig(reuse_frames=reuse)
    cfg.tower.train_mode = "full"
    return VisionEncoder(cfg, d_model=32).eval()


def _tower_batch_sizes(encoder: VisionEncoder) -> list[int]:
    """The number of frames of each tower call from now on."""
    seen: list[int] = []
    encoder.tower.register_forward_hook(lambda module, args, kwargs, out: seen.append(kwargs["pixel_values"].shape[0]),
                                        with_kwargs=True)
    return seen


def _histories_that_share_frames() -> torch.Tensor:
    """Two samples of one sequence 0.4 s apart: the second's history is the first's shifted by one frame."""
    gen = torch.Generator().manual_seed(3)
    frames = torch.randint(0, 256, (6, 3, 64, 128), generator=gen, dtype=torch.uint8)
    return torch.stack([frames[0:5], frames[1:6]])  # 10 frame slots, 6 distinct frames


def test_inference_runs_each_distinct_frame_once_and_gives_the_same_tokens():
    images = _histories_that_share_frames()
    reusing, plain = _encoder(True), _encoder(False)
    seen = _tower_batch_sizes(reusing)
    with torch.no_grad():
        shared, every = reusing(images), plain(images)
    assert seen == [6]  # not 10
    assert shared.shape == every.shape == (2, 5 * 8, 32)
    assert torch.allclose(shared, every, atol=1e-5)
    with torch.no_grad():
        reusing.frame_embedding.zero_()  # then a frame's tokens are the same in whichever slot it sits
        shared = reusing(images)
    assert torch.equal(shared[0, 8:], shared[1, :32])  # frames 1-4 of the first = frames 0-3 of the second


def test_training_runs_every_frame_bit_for_bit():
    images = _histories_that_share_frames()
    reusing, plain = _encoder(True), _encoder(False)
    seen = _tower_batch_sizes(reusing)
    tokens = reusing(images)
    assert seen == [10]
    assert torch.equal(tokens, plain(images))
    tokens.sum().backward()  # the gradient path is the plain one
    assert reusing.proj.weight.grad is not None
