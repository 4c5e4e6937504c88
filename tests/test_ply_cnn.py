"""003 III-C's depth-CNN ensemble: the three variants' and the reference net's shapes, the reference's
size by hand, the ensemble's mean on a known input, and its file (round trip, damaged, foreign)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from shapeservo.errors import BadInput, CorruptFile
from shapeservo.features.ply_cnn import (
    FORMAT,
    FORMAT_VERSION,
    VARIANTS,
    PlyEnsemble,
    ReferenceNet,
    Scaling,
    VggConfig,
    VggRegressor,
    load_ensemble,
    reference_config,
    save_ensemble,
)

SCALING = Scaling(depth=1.0, mean=(0.0, 0.675, 0.0), std=(0.1, 0.1, 0.1))


def constant_net(cfg: VggConfig, value: tuple[float, float, float], size: int = 64) -> VggRegressor:
    """A variant whose output layer gives ``value`` whatever the image (weights 0, bias ``value``)."""
    net = VggRegressor(cfg, size)
    last = net.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor(value))
    return net


def ensemble_of(size: int = 64, meta: dict | None = None) -> PlyEnsemble:
    torch.manual_seed(3)
    names = list(VARIANTS)
    nets = [VggRegressor(VARIANTS[n], size) for n in names]
    for net in nets:  # BatchNorm statistics off their defaults, so a round trip has something to keep
        net.train()
        net(torch.rand(8, 1, size, size))
    return PlyEnsemble(names, [VARIANTS[n] for n in names], nets, SCALING, size, meta)


@pytest.mark.parametrize("size", [128, 64])
def test_every_variant_and_the_reference_give_three_outputs(size: int) -> None:
    x = torch.rand(2, 1, size, size)
    for name, cfg in VARIANTS.items():
        net = VggRegressor(cfg, size).eval()
        assert net(x).shape == (2, 3), name
    assert ReferenceNet(size=size).eval()(x).shape == (2, 3)
    assert VggRegressor(replace(VARIANTS["a"], dropout=0.0), size).layers[-2].p == 0.0


def test_the_variants_differ_in_blocks_kernels_and_strides() -> None:
    a, b, c = VARIANTS["a"], VARIANTS["b"], VARIANTS["c"]
    assert len({len(v.blocks) for v in (a, b, c)}) >= 2
    assert len({v.kernel for v in (a, b, c)}) == 2
    assert len({(v.stride, v.pool, v.pool_stride) for v in (a, b, c)}) == 3
    convs = [m for m in VggRegressor(b).modules() if isinstance(m, torch.nn.Conv2d)]
    pools = [m for m in VggRegressor(b).modules() if isinstance(m, torch.nn.MaxPool2d)]
    assert len(convs) == 2 * len(b.blocks) and len(pools) == len(b.blocks)
    assert [m.stride for m in convs[:2]] == [(b.stride, b.stride), (1, 1)]


def test_the_reference_net_has_the_parameters_counted_by_hand() -> None:
    # BatchNorm2d(c_in) before each 5x5 convolution (the first one's is the input's): 2 parameters per channel
    batch_norm = 2 * (1 + 32 + 64 * 4)
    convs = (25 * 1 * 32 + 32) + (25 * 32 * 64 + 64) + 4 * (25 * 64 * 64 + 64)
    dense = (16 * 16 * 64 * 500 + 500) + (500 * 100 + 100) + (100 * 3 + 3)
    assert batch_norm + convs + dense == 8_705_433
    assert sum(p.numel() for p in ReferenceNet().parameters()) == 8_705_433
    cfg = reference_config()
    assert (cfg.channels, cfg.kernel, cfg.fc, cfg.dropout) == ((32, 64, 64, 64, 64, 64), 5, (500, 100), 0.25)


def test_bad_configs_are_refused() -> None:
    with pytest.raises(BadInput, match="kernel"):
        VggConfig(kernel=4)
    with pytest.raises(BadInput, match="dropout"):
        VggConfig(dropout=1.5)
    with pytest.raises(BadInput, match="nothing"):
        VggRegressor(VggConfig(blocks=(8,) * 6), size=32)


def test_the_ensemble_is_the_mean_of_its_members() -> None:
    values = [(1.0, 0.0, -1.0), (2.0, -1.0, 0.0), (0.0, 4.0, 2.0)]
    nets = [constant_net(VARIANTS[n], v) for n, v in zip(VARIANTS, values)]
    ensemble = PlyEnsemble(list(VARIANTS), list(VARIANTS.values()), nets, SCALING, 64)
    images = np.random.default_rng(0).uniform(0.5, 1.0, (4, 64, 64)).astype(np.float32)
    members = ensemble.predict_members(images)
    expected = np.array(SCALING.mean) + np.array(SCALING.std) * np.array(values)  # d = mean + std * output
    assert members.shape == (3, 4, 3) and members.dtype == np.float64
    assert np.allclose(members, expected[:, None, :], atol=1e-6)
    assert np.allclose(ensemble.predict(images), [0.1, 0.675 + 0.1, 0.1 / 3], atol=1e-6)
    with pytest.raises(BadInput, match=r"\(\*, 64, 64\)"):
        ensemble.predict(images[:, :16])
    with pytest.raises(BadInput, match="non-finite"):
        ensemble.predict(np.full((1, 64, 64), np.nan, dtype=np.float32))


def test_images_that_are_not_real_float32_depths_are_refused_by_name() -> None:
    ensemble = PlyEnsemble(["a"], [VARIANTS["a"]], [constant_net(VARIANTS["a"], (0.0, 0.0, 0.0))], SCALING, 64)
    images = np.full((1, 64, 64), 0.5)
    mixed = images.astype(object)
    mixed[0, 3, 3] = "x"
    for bad, why in ((images + 1j, "complex"), (np.full((1, 64, 64), "x"), "cannot convert"), (mixed, "cannot convert"),
                     (images * 1e300, "beyond float32's range"), (-images * 1e300, "beyond float32's range"),
                     (images * np.inf, "non-finite")):
        with pytest.raises(BadInput, match=why) as info:
            ensemble.predict(bad)
        assert "ply ensemble images" in str(info.value)
    with pytest.raises(BadInput, match="beyond float32's range"):
        ensemble.predict_members(images * 1e300)
    np.testing.assert_allclose(ensemble.predict(images), [SCALING.mean], atol=1e-6)  # a float64 image is read


def test_a_saved_ensemble_loads_with_identical_predictions(tmp_path: Path) -> None:
    meta = {"preprocessing": {"size": 64, "depth_range": [0.3, 1.2]}, "seed": 7}
    ensemble = ensemble_of(meta=meta)
    save_ensemble(tmp_path / "e.pt", ensemble)
    loaded = load_ensemble(tmp_path / "e.pt")
    images = np.random.default_rng(1).uniform(0.0, 1.0, (5, 64, 64)).astype(np.float32)
    assert np.array_equal(loaded.predict_members(images), ensemble.predict_members(images))
    assert loaded.names == ("a", "b", "c") and loaded.configs == ensemble.configs
    assert loaded.meta == meta and loaded.scaling == SCALING and loaded.size == 64
    assert not any(n.training for n in loaded.nets)
    with torch.no_grad():  # the frozen, batch-norm-folded nets predict what the eager ones do
        eager = [SCALING.displacement(net(torch.from_numpy(images)[:, None])).numpy() for net in loaded.nets]
    assert np.allclose(loaded.predict_members(images), eager, atol=1e-6)
    with pytest.raises(BadInput, match="plain JSON"):
        save_ensemble(tmp_path / "bad.pt", PlyEnsemble(["a"], [VARIANTS["a"]], [loaded.nets[0]], SCALING, 64,
                                                       {"intrinsics": np.eye(3)}))


def test_a_missing_truncated_or_foreign_file_is_a_corrupt_file(tmp_path: Path) -> None:
    good = tmp_path / "e.pt"
    save_ensemble(good, ensemble_of())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:500])
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    wrong = tmp_path / "wrong.pt"
    state = torch.load(good, weights_only=True)
    state["members"][1]["model"] = state["members"][0]["model"]  # b's file holds a's weights
    torch.save(state, wrong)
    old = tmp_path / "old.pt"
    torch.save({"format": FORMAT, "format_version": FORMAT_VERSION + 1}, old)
    pickled = tmp_path / "pickled.pt"  # an object torch's weights-only loader refuses
    torch.save({"format": FORMAT, "object": CorruptFile("x")}, pickled)
    text = tmp_path / "text.pt"
    text.write_text("not a checkpoint\n")
    for path in (pickled, text):  # one line, and no advice to load it unsafely
        with pytest.raises(CorruptFile, match="not a shapeservo ply CNN ensemble: torch's weights-only loader") as info:
            load_ensemble(path)
        assert "\n" not in str(info.value) and "weights_only" not in str(info.value)
    for path, why in ((truncated, "cannot read"), (foreign, "not a shapeservo ply CNN ensemble"),
                      (wrong, "not a valid ply CNN ensemble"), (old, "format version"),
                      (tmp_path / "missing.pt", "no such file")):
        with pytest.raises(CorruptFile, match=why) as info:
            load_ensemble(path)
        assert str(path) in str(info.value)
