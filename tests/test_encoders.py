import json
import math

import numpy as np
import pytest
import torch

from visuomotor.encoders import (
    CAEConfig,
    ConvAutoencoder,
    ImageShapeError,
    SpatialAEConfig,
    SpatialAutoencoder,
    SpatialSoftmax,
    build_encoder,
    load_encoder,
)
from visuomotor.encoders.keypoints import KalmanFilter, SelectionConfig, select_points
from visuomotor.encoders.spatial import presence, smoothness_penalty
from visuomotor.encoders.train import EncoderTrainConfig
from visuomotor.training.checkpoint import CheckpointError, save_checkpoint


def test_spatial_softmax_finds_a_bright_spot():
    h = w = 21
    fmap = torch.zeros(1, 2, h, w)
    fmap[0, 0, 5, 15] = 50.0  # row 5, column 15
    fmap[0, 1, 10, 10] = 50.0  # the centre
    pts = SpatialSoftmax(h, w, temperature=1.0)(fmap)
    step = 2 / (w - 1)
    assert pts[0, 0, 0].item() == pytest.approx(-1 + 15 * step, abs=1e-4)  # x from the column
    assert pts[0, 0, 1].item() == pytest.approx(-1 + 5 * step, abs=1e-4)  # y from the row
    assert torch.allclose(pts[0, 1], torch.zeros(2), atol=1e-4)


def test_lower_temperature_is_closer_to_the_argmax():
    torch.manual_seed(0)
    fmap = torch.rand(1, 1, 16, 16)
    fmap[0, 0, 3, 12] += 1.0
    target = torch.tensor([-1 + 12 * 2 / 15, -1 + 3 * 2 / 15])
    errs = [(SpatialSoftmax(16, 16, t)(fmap)[0, 0] - target).norm().item() for t in (1.0, 0.3, 0.1, 0.03)]
    assert errs == sorted(errs, reverse=True)
    assert errs[-1] < 0.02 < errs[0]


def test_presence_is_high_for_a_spot_and_low_for_two():
    fmap = torch.full((1, 2, 16, 16), -1e4)
    fmap[0, 0, 8, 8] = 0.0
    fmap[0, 1, 2, 2] = 0.0
    fmap[0, 1, 13, 13] = 0.0  # mass split between two corners: the expectation lies between them
    sm = SpatialSoftmax(16, 16)
    dist = sm.distribution(fmap)
    p = presence(dist, sm.expectation(dist), radius=0.15)
    assert p[0, 0] > 0.99 and p[0, 1] < 0.01


def test_smoothness_penalty_is_zero_on_constant_velocity():
    t = torch.arange(5.0)[None, :, None, None]
    pts = torch.cat([0.1 * t - 0.3, -0.05 * t + 0.2], dim=-1).expand(2, 5, 3, 2)  # [N, T, C, 2]
    assert smoothness_penalty(pts).item() == pytest.approx(0.0, abs=1e-12)
    bent = pts.clone()
    bent[:, 2] += 0.1
    assert smoothness_penalty(bent).item() > 0.01


def test_kalman_filter_matches_a_hand_computed_step():
    dt, q, r = 0.1, 2.0, 0.01
    kf = KalmanFilter(1, dt, process_noise=q, measurement_noise=r, min_presence=0.3)
    kf.step(np.array([[0.0, 0.0]]), np.array([1.0]))
    pos, vel = kf.step(np.array([[0.1, -0.2]]), np.array([1.0]))
    # By hand: P0 = diag(r, 1); P- = F P0 F^T + Q; K = P-[:, 0] / (P-[0, 0] + r); x = K * z.
    F = np.array([[1, dt], [0, 1]])
    Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    Pm = F @ np.diag([r, 1.0]) @ F.T + Q
    K = Pm[:, 0] / (Pm[0, 0] + r)
    assert pos[0] == pytest.approx(K[0] * np.array([0.1, -0.2]))
    assert vel[0] == pytest.approx(K[1] * np.array([0.1, -0.2]))


def test_kalman_filter_predicts_through_missing_measurements():
    kf = KalmanFilter(1, 0.1, process_noise=1e-4, measurement_noise=1e-6)
    for t in range(20):  # constant velocity 0.5 per second in x
        kf.step(np.array([[0.05 * t, 0.0]]), np.array([1.0]))
    pos, vel = kf.step(np.array([[9.0, 9.0]]), np.array([0.0]))  # absent: the outlier is ignored
    assert pos[0, 0] == pytest.approx(0.05 * 20, abs=1e-3) and pos[0, 1] == pytest.approx(0.0, abs=1e-3)
    assert vel[0, 0] == pytest.approx(0.5, abs=1e-2)


def test_selection_keeps_present_moving_smooth_points():
    n = 60
    t = np.arange(n) / n
    pts = np.zeros((n, 4, 2))
    pts[:, 0, 0] = np.sin(2 * np.pi * t)  # moves smoothly
    pts[:, 1] = 0.3  # static
    pts[:, 2, 0] = np.random.default_rng(0).uniform(-1, 1, n)  # jumps around
    pts[:, 3, 0] = np.cos(2 * np.pi * t)  # moves, but is rarely present
    pres = np.ones((n, 4))
    pres[:, 3] = 0.1
    windows = np.stack([np.arange(0, n - 2), np.arange(1, n - 1), np.arange(2, n)], axis=1)
    doc = select_points(pts, pres, windows, SelectionConfig())
    assert doc["kept"] == [0]
    reasons = [r["reason"] for r in doc["points"]]
    assert reasons[1].startswith("static") and reasons[2].startswith("jittery") and reasons[3].startswith("presence")

    # Nothing passes: the fallback is the most present *moving* point (0, presence 0.2), not a still one (1, 0.9).
    pres[:, 0] = 0.2
    pres[:, 1] = 0.9
    doc = select_points(pts, pres, windows, SelectionConfig())
    assert doc["kept"] == [0] and "moving" in doc["points"][0]["reason"]
    pts[:, 0] = 0.5  # now no point moves smoothly: the most present point of all
    pts[:, 3] = 0.1
    pres[:, 2] = 0.5
    doc = select_points(pts, pres, windows, SelectionConfig())
    assert doc["kept"] == [1] and "none moves smoothly" in doc["points"][1]["reason"]


ENCODERS = [
    lambda: ConvAutoencoder(CAEConfig(image_size=32, channels=(8, 8), features=6)),
    lambda: SpatialAutoencoder(
        SpatialAEConfig(image_size=32, channels=(8, 4), kernels=(5, 3), strides=(2, 1), decoded_size=16)
    ),
]


@pytest.mark.parametrize("make", ENCODERS, ids=["cae", "spatial"])
def test_encoder_contract_and_save_load(make, tmp_path):
    torch.manual_seed(0)
    enc = make().eval()
    imgs = torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8)
    before = imgs.clone()
    f = enc.encode(imgs)
    assert f.shape == enc.output_shape(4) and torch.equal(imgs, before)  # input not mutated
    assert torch.allclose(enc.encode(imgs.float() / 255), f, atol=1e-6)  # uint8 and float agree
    enc.fit_normalisation(enc.raw_features(enc.preprocess(imgs)))
    f = enc.encode(imgs)
    # The contract holds exactly, whatever the kernels round: on the fitted images, on images never seen
    # (their features fall outside the fitted range), on extreme ones; the unclamped features do leave it.
    unseen = torch.randint(0, 256, (64, 3, 32, 32), dtype=torch.uint8)
    extremes = torch.stack([torch.zeros(3, 32, 32), torch.ones(3, 32, 32)]).mul(255).to(torch.uint8)
    for batch in (imgs, unseen, extremes):
        g = enc.encode(batch)
        assert g.min() >= -1.0 and g.max() <= 1.0 and torch.isfinite(g).all()
    assert enc.normalised_features(unseen).abs().max() > 1.0
    assert torch.equal(enc.encode(unseen), enc.normalised_features(unseen).clamp(-1, 1))
    from dataclasses import asdict

    save_checkpoint(tmp_path, "encoder", enc.kind, asdict(enc.config), enc.state_dict())
    back = load_encoder(tmp_path)
    assert torch.equal(back.encode(imgs), f)
    with pytest.raises(ImageShapeError, match=r"takes images \[B, 3, 32, 32\], got \[4, 32, 32, 3\]"):
        enc.encode(imgs.permute(0, 2, 3, 1))
    with pytest.raises(ImageShapeError, match="trained at 32x32"):
        enc.encode(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


def test_checkpoint_for_another_model_or_missing_tensors(tmp_path):
    cae = ENCODERS[0]()
    from dataclasses import asdict

    save_checkpoint(tmp_path / "a", "policy", "lstm", {}, cae.state_dict())
    with pytest.raises(CheckpointError, match="not of an 'encoder'"):
        load_encoder(tmp_path / "a")
    sd = cae.state_dict()
    sd.pop("to_features.weight")
    save_checkpoint(tmp_path / "b", "encoder", "cae", asdict(cae.config), sd)
    with pytest.raises(CheckpointError, match=r"missing \['to_features.weight'\]"):
        load_encoder(tmp_path / "b")
    with pytest.raises(CheckpointError, match=r"no config\.json"):
        load_encoder(tmp_path / "none")


def test_same_seed_same_weights():
    def make():
        torch.manual_seed(3)
        return build_encoder(
            "spatial", {"image_size": 32, "channels": (8, 4), "kernels": (5, 3), "strides": (2, 1), "decoded_size": 16}
        )

    a, b = make(), make()
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))


def _dot_frames(n: int = 240, size: int = 32, seed: int = 0) -> tuple[torch.Tensor, np.ndarray]:
    """Frames of one bright dot moving smoothly on a dark background, and its true (x, y) in [-1, 1]."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    phase = rng.uniform(0, 2 * math.pi, 2)
    cx = 0.6 * np.sin(2 * math.pi * t / 60 + phase[0])
    cy = 0.6 * np.sin(2 * math.pi * t / 47 + phase[1])
    grid = np.linspace(-1, 1, size)
    xx, yy = np.meshgrid(grid, grid)
    imgs = np.zeros((n, 3, size, size), np.uint8)
    for i in range(n):
        blob = np.exp(-((xx - cx[i]) ** 2 + (yy - cy[i]) ** 2) / (2 * 0.06**2))
        imgs[i, 0] = (255 * blob).astype(np.uint8)
        imgs[i, 1] = (200 * blob).astype(np.uint8)
    return torch.from_numpy(imgs), np.stack([cx, cy], axis=1)


def test_spatial_autoencoder_learns_to_track_a_moving_dot():
    torch.manual_seed(0)
    images, truth = _dot_frames()
    enc = SpatialAutoencoder(
        SpatialAEConfig(
            image_size=32, channels=(16, 8), kernels=(5, 5), strides=(1, 1), decoded_size=16, smoothness=1.0
        )
    )
    opt = torch.optim.Adam(enc.parameters(), lr=3e-3)
    windows = np.stack([np.arange(i, i + 3) for i in range(0, len(images) - 2, 3)])
    for epoch in range(10):
        for w in np.array_split(np.random.default_rng(epoch).permutation(windows), 4):
            loss, _ = enc.loss({"images": images[torch.from_numpy(w.reshape(-1))], "window": 3})
            opt.zero_grad()
            loss.backward()
            opt.step()
    points, pres = enc.presence(images)
    kept = select_points(points.numpy(), pres.numpy(), windows, SelectionConfig())["kept"]
    pix = 2 / 31  # one pixel in [-1, 1] units
    # A kept point follows the dot within 1 pixel (after a linear map: a point's frame is the image's,
    # up to the offset of the convolution's receptive field).
    errs = {}
    for c in kept:
        a = np.c_[points[:, c].numpy(), np.ones(len(truth))]
        w, *_ = np.linalg.lstsq(a, truth, rcond=None)
        errs[c] = float(np.linalg.norm(a @ w - truth, axis=1).mean())
    best = min(errs, key=errs.get)
    assert errs[best] < pix, f"best kept point error {errs[best] / pix:.2f} px"


def test_spatial_inference_path_equals_the_training_path_and_follows_weight_changes():
    torch.manual_seed(0)
    enc = ENCODERS[1]()
    imgs = torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
    enc.train()
    for _ in range(3):  # non-trivial batch-norm statistics
        enc.loss({"images": imgs})
    enc.eval()
    x = enc.preprocess(imgs)
    with torch.enable_grad():
        reference = enc.raw_features(x).detach()  # the training path (autograd on)
    with torch.no_grad():
        fast = enc.raw_features(x)  # folded batch norm, channels-last
    # Points lie in [-1, 1]; the two paths sum the same products (<= 800 per output, a 1024-cell
    # expectation) in another order, so they differ by a few float32 ulps of O(1) values (~1e-6, whatever
    # the kernels): 1e-5 leaves ten times that.
    assert torch.allclose(fast, reference, atol=1e-5) and not torch.equal(fast, torch.zeros_like(fast))
    with torch.no_grad():
        enc.conv[0].weight.mul_(-1.0)  # a weight change must not be served from the folded cache
        changed = enc.raw_features(x)
    with torch.enable_grad():
        assert torch.allclose(changed, enc.raw_features(x).detach(), atol=1e-5)
    assert not torch.allclose(changed, fast, atol=1e-3)


def test_folded_layers_by_nnpack_equal_the_plain_convolutions():
    from visuomotor.encoders.spatial import _run_folded, nnpack_ready

    if not nnpack_ready():
        pytest.skip("this PyTorch build has no usable NNPACK")
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 3, 16, 16, generator=g)
    layers = [
        (torch.randn(8, 3, 5, 5, generator=g), torch.randn(8, generator=g), (2, 2), (2, 2)),  # oneDNN
        (torch.randn(6, 8, 5, 5, generator=g), torch.randn(6, generator=g), (1, 1), (2, 2)),  # NNPACK
    ]
    with torch.no_grad():
        fast = _run_folded(x, layers)
        h = x
        for w, b, stride, pad in layers:
            h = torch.relu(torch.nn.functional.conv2d(h, w, b, stride, pad))
        one = _run_folded(x[2:3], layers)
    assert fast.shape == h.shape == (4, 6, 8, 8)
    assert torch.allclose(fast, h, atol=1e-4, rtol=1e-5)
    assert torch.allclose(one, fast[2:3], atol=1e-6)  # an image alone as in a batch


def test_folded_layers_fall_back_to_onednn_when_nnpack_fails(monkeypatch):
    from visuomotor.encoders import spatial

    def refuse(*args, **kwargs):
        raise RuntimeError("NNPACK SpatialConvolution_updateOutput failed")

    monkeypatch.setattr(spatial, "_NNPACK", True)
    monkeypatch.setattr(torch, "_nnpack_spatial_convolution", refuse)
    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(2, 4, 8, 8, generator=g), torch.randn(3, 4, 3, 3, generator=g), torch.zeros(3)
    with torch.no_grad(), pytest.warns(RuntimeWarning, match="NNPACK"):
        out = spatial._run_folded(x, [(w, b, (1, 1), (1, 1))])
    assert torch.allclose(out, torch.relu(torch.nn.functional.conv2d(x, w, b, 1, 1)), atol=1e-6)
    assert not spatial.nnpack_ready()  # oneDNN from then on


def test_spatial_encode_gives_the_same_bits_on_one_thread_or_two_and_alone_or_in_a_batch():
    # train-policy computes the image features on the caller's threads and trains on one: its result
    # must not depend on how many threads the features took.
    torch.manual_seed(0)
    enc = SpatialAutoencoder(SpatialAEConfig()).eval()
    imgs = torch.randint(0, 256, (40, 3, 64, 64), dtype=torch.uint8)
    threads = torch.get_num_threads()
    try:
        out = []
        for n in (1, 2):
            torch.set_num_threads(n)
            out.append(enc.encode(imgs))
        alone = torch.cat([enc.encode(imgs[i : i + 1]) for i in (0, 17, 39)])
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(out[0], out[1])
    # The control loop encodes one image at a time: the same bits as the batched features it trained on.
    assert torch.equal(alone, out[1][[0, 17, 39]])


def test_colour_jitter_shifts_each_window_by_one_seeded_offset():
    from visuomotor.data.frames import FrameSet
    from visuomotor.encoders.train import WindowBatches

    n = 12
    images = torch.full((n, 3, 8, 8), 128, dtype=torch.uint8)
    images[0, 0] = 250  # clipped at 255, not wrapped
    frames = FrameSet(images, np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n, int), np.arange(n), "x")
    plain = WindowBatches(frames, 2, seed=0, epoch=1)[0]["images"]
    a = WindowBatches(frames, 2, seed=0, epoch=1, jitter=0.1)[0]["images"]
    assert torch.equal(a, WindowBatches(frames, 2, seed=0, epoch=1, jitter=0.1)[0]["images"])  # seeded
    assert not torch.equal(a, WindowBatches(frames, 2, seed=0, epoch=2, jitter=0.1)[0]["images"])
    shift = a.to(torch.int16) - plain.to(torch.int16)
    windows = shift.view(2, 3, 3, 8, 8)
    unclipped = plain.view(2, 3, 3, 8, 8) < 200
    for w in range(2):  # one offset per window and channel, within +-0.1 * 255
        for c in range(3):
            values = windows[w, :, c][unclipped[w, :, c]].unique()
            assert len(values) == 1 and abs(int(values[0])) <= 26
    assert a.dtype == torch.uint8 and int(a.max()) <= 255
    assert torch.equal(WindowBatches(frames, 2, seed=None, epoch=0, jitter=0.1)[0]["images"], images[:6])  # val


def test_spatial_encode_runs_the_kept_channels_only_and_equals_the_full_path():
    torch.manual_seed(0)
    enc = ENCODERS[1]()
    imgs = torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
    enc.train()
    for _ in range(3):
        enc.loss({"images": imgs})
    enc.eval()
    with torch.no_grad():
        enc.fit_normalisation(enc.raw_features(enc.preprocess(imgs)) * 1.1)
        enc.kept.zero_()
        enc.kept[[1, 3]] = 1.0
    full = enc.normalise(enc.raw_features(enc.preprocess(imgs)))  # the training path (autograd on)
    with torch.no_grad():
        folded = enc.normalise(enc.raw_features(enc.preprocess(imgs)))  # all channels, folded layers
    fast = enc.normalised_features(imgs)
    # Within float32 rounding of the points (~1e-7 in [-1, 1]), magnified by the normalisation's
    # 2 / (hi - lo) (here ~150: three images barely move a point).
    tol = 2e-7 * float(2.0 / (enc.feature_max - enc.feature_min).min())
    assert fast.shape == (3, 4) and torch.allclose(fast, full, atol=tol) and torch.allclose(fast, folded, atol=tol)
    with torch.no_grad():
        enc.kept[3] = 0.0  # a new selection, a new range and new weights are not served from a cache
    assert torch.allclose(
        enc.normalised_features(imgs), enc.normalise(enc.raw_features(enc.preprocess(imgs))), atol=tol
    )
    with torch.no_grad():
        enc.feature_max.mul_(2.0)
        enc.conv[-3].weight.mul_(-1.0)
    assert torch.allclose(
        enc.normalised_features(imgs), enc.normalise(enc.raw_features(enc.preprocess(imgs))), atol=1e-5
    )
    before = enc.normalised_features(imgs)
    with torch.no_grad():
        enc.softmax.log_temperature.add_(1.0)  # the temperature is folded into the last layer: refolded
    after = enc.normalised_features(imgs)
    assert torch.allclose(after, enc.normalise(enc.raw_features(enc.preprocess(imgs))), atol=1e-5)
    assert not torch.allclose(after, before, atol=1e-3)


def _changed_scenes(frames: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The frames with every colour channel shifted by up to 30% of the range and a still square of a
    random colour painted in: scenes the encoder never saw."""
    out = np.clip(frames.astype(np.float32) + rng.uniform(-0.3, 0.3, 3) * 255.0, 0, 255).astype(np.uint8)
    y, x = rng.integers(0, frames.shape[1] - 8, size=2)
    out[:, y : y + 8, x : x + 8] = rng.integers(0, 256, size=3, dtype=np.uint8)
    return out


def test_encode_stays_in_range_on_real_and_unseen_images(small_dataset, small_encoder):
    """``encode`` keeps its [-1, 1] contract on a real trained encoder: on its own training frames (the
    range was fitted on them, through another kernel path than the control loop's, so rounding alone
    could leave it), on changed scenes (shifted table colour, an extra shape) and on random images."""
    from visuomotor.data.episodes import EpisodeDataset
    from visuomotor.encoders import load_encoder
    from visuomotor.encoders.base import hwc_to_chw

    enc = load_encoder(small_encoder)
    with EpisodeDataset(small_dataset) as ds:
        frames = np.concatenate([ep.images for ep in ds])
    rng = np.random.default_rng(0)
    batches = {
        "training frames": frames,
        "changed scenes": _changed_scenes(frames, rng),
        "random": rng.integers(0, 256, size=(64, *frames.shape[1:]), dtype=np.uint8),
    }
    outside = 0.0
    for name, images in batches.items():
        chw = hwc_to_chw(torch.from_numpy(images))
        f = torch.cat([enc.encode(chw[i : i + 256]) for i in range(0, len(chw), 256)])
        assert torch.isfinite(f).all() and f.min() >= -1.0 and f.max() <= 1.0, name
        one = enc.encode(chw[:1])  # the control loop's batch of one
        assert one.min() >= -1.0 and one.max() <= 1.0, name
        outside = max(outside, float(enc.normalised_features(chw[:256]).abs().max()))
    assert outside > 1.0  # the unclamped features do leave the range on some of these images


def test_encoder_folders_from_before_an_option_was_removed(small_encoder, tmp_path):
    """A spatial encoder folder that stores a removed readout option at its off value loads as it did;
    one trained with it on is refused by name, not silently read another way."""
    import json
    import shutil

    from visuomotor.encoders import load_encoder

    folder = tmp_path / "enc"
    shutil.copytree(small_encoder, folder)
    doc = json.loads((folder / "config.json").read_text())
    images = torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8)
    for value, loads in ((0, True), (4, False)):
        doc["config"]["readout_window"] = value
        (folder / "config.json").write_text(json.dumps(doc))
        if loads:
            assert torch.equal(load_encoder(folder).encode(images), load_encoder(small_encoder).encode(images))
        else:
            with pytest.raises(CheckpointError, match=r"readout_window.*f1b886c"):
                load_encoder(folder)


def test_each_point_draws_its_template_where_it_is_and_learns_from_it():
    """The sprite decoder: a point's template lands at the point's position (within the Gaussian's
    sampling), moves with it, and the reconstruction's gradient reaches the point's coordinates."""
    enc = SpatialAutoencoder(
        SpatialAEConfig(image_size=32, channels=(8, 2), kernels=(3, 3), strides=(1, 1), decoded_size=16)
    )
    assert enc.sprites is not None
    with torch.no_grad():
        enc.decoder.weight.zero_()
        enc.decoder.bias.zero_()
        assert torch.equal(enc.sprites.weight, torch.zeros_like(enc.sprites.weight))  # starts as the paper's
        enc.sprites.weight[0, 0, 3, 3] = 1.0  # point 0 draws a dot; point 1 nothing
    grid = torch.linspace(-1, 1, 16)
    for x, y in ((-0.6, 0.2), (0.47, -0.73)):
        points = torch.tensor([[[x, y], [0.0, 0.0]]], requires_grad=True)
        image = enc.decode(points)[0]
        row, col = divmod(int(image.argmax()), 16)
        assert abs(float(grid[col]) - x) <= 1 / 15 and abs(float(grid[row]) - y) <= 1 / 15  # the nearest cell
        image[row, col + 1].backward()  # more brightness to the right: the point must move right
        assert points.grad[0, 0, 0] > 0 and torch.equal(points.grad[0, 1], torch.zeros(2))
    assert SpatialAutoencoder(SpatialAEConfig(sprite_kernel=0)).sprites is None
    with pytest.raises(ValueError, match="sprite_kernel must be 0 or odd"):
        SpatialAEConfig(sprite_kernel=4)


def test_encoder_folders_from_before_the_point_templates_load_with_the_linear_decoder(tmp_path):
    from visuomotor.encoders import load_encoder

    enc = SpatialAutoencoder(SpatialAEConfig(sprite_kernel=0))
    folder = tmp_path / "old"
    config = {k: v for k, v in vars(enc.config).items() if k not in ("sprite_kernel", "sprite_sigma")}
    save_checkpoint(folder, "encoder", "spatial", config, enc.state_dict(), {})
    loaded = load_encoder(folder)
    assert isinstance(loaded, SpatialAutoencoder) and loaded.sprites is None and loaded.config.sprite_kernel == 0


def test_train_encoder_keeps_the_best_scored_of_its_candidates(small_dataset, tmp_path):
    """``train-encoder --candidates 2``: two seeds train a short while, the best-scored one (its kept
    points alone) continues to the full epochs and is the encoder; the scores are kept beside it."""
    from visuomotor.cli import main
    from visuomotor.encoders.train import candidate_score

    out = tmp_path / "enc"
    args = ["train-encoder", "--data", str(small_dataset), "--out", str(out), "--seed", "4", "--epochs", "2"]
    args += ["--candidates", "2", "--candidate-epochs", "1", "--points", "8", "--quiet"]
    assert main(args) == 0
    doc = json.loads((tmp_path / "enc.candidates" / "candidates.json").read_text())
    assert [c["seed"] for c in doc["candidates"]] == [4, 1004] and [c["epochs"] for c in doc["candidates"]] == [1, 1]
    scores = [c["score"] for c in doc["candidates"]]
    assert doc["chosen"] == int(np.argmax(scores))
    chosen = tmp_path / "enc.candidates" / str(doc["chosen"])
    assert (out / "model.safetensors").read_bytes() == (chosen / "model.safetensors").read_bytes()
    keypoints = json.loads((out / "keypoints.json").read_text())
    assert keypoints == json.loads((chosen / "keypoints.json").read_text()) and candidate_score(keypoints) >= 0
    assert json.loads((out / "config.json").read_text())["train"]["seed"] == doc["candidates"][doc["chosen"]]["seed"]
    assert main(args) == 2  # a finished encoder is replaced only with --overwrite
    with pytest.raises(ValueError, match="candidates"):
        EncoderTrainConfig(data="d.h5", out="o", candidates=0)
