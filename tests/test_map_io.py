"""Map PLY (3DGS layout + sem_0..5), checkpoints and rendering from a saved map."""
import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from arborsplat_ti.data.formats import DatasetError
from arborsplat_ti.mapping.gaussians import FIELDS, GaussianStore
from arborsplat_ti.mapping.map_io import (
    load_checkpoint, load_map, read_map_ply, save_checkpoint, save_map,
)
from arborsplat_ti.mapping.render import render_pose
from arborsplat_ti.mapping.sh import num_rest
from kernels.rasterize import rasterize

LRS = {"means": 1e-3, "log_scales": 5e-3, "quats": 1e-3, "opacity_logits": 5e-2, "sh_dc": 2.5e-3,
       "sh_rest": 1e-4, "sem_logits": 5e-2}


def random_fields(n, sh_degree, gen, center=(0.0, 0.0, 4.0), spread=(2.0, 1.0, 1.5)):
    means = torch.randn(n, 3, generator=gen) * torch.tensor(spread) + torch.tensor(center)
    return {
        "means": means,
        "log_scales": torch.log(torch.rand(n, 3, generator=gen) * 0.08 + 0.01),
        "quats": torch.randn(n, 4, generator=gen),
        "opacity_logits": torch.randn(n, generator=gen),
        "sh_dc": torch.randn(n, 3, generator=gen) * 0.5,
        "sh_rest": torch.randn(n, num_rest(sh_degree), 3, generator=gen) * 0.1,
        "sem_logits": torch.randn(n, 6, generator=gen),
    }


def populated_store(sh_degree=0, n=3000, seed=0):
    """A store with moments from two Adam steps and both an active and a dormant set."""
    gen = torch.Generator().manual_seed(seed)
    store = GaussianStore(torch.device("cpu"), sh_degree=sh_degree, lrs=LRS, voxel_size_m=0.1)
    store.add(random_fields(n, sh_degree, gen))
    for _ in range(2):
        store.zero_grad()
        for name in store.trainable:
            store.active[name].grad = torch.randn(store.active[name].shape, generator=gen)
        store.step(torch.ones(store.n_active, dtype=torch.bool))
    # keep active the Gaussians near half of the means: the rest becomes a dormant block
    pts = store.active["means"].detach()[: n // 2]
    store.activate(pts)
    assert store.n_active > 0 and store.n_dormant > 0
    return store


@pytest.mark.parametrize("sh_degree", [0, 1, 3])
def test_ply_round_trip_is_exact_and_has_the_3dgs_layout(tmp_path, sh_degree):
    store = populated_store(sh_degree)
    path = tmp_path / "map.ply"
    assert save_map(path, store) == len(store)
    ply = PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<"
    names = [p.name for p in ply["vertex"].properties]
    rest = [f"f_rest_{i}" for i in range(45)] if sh_degree else []
    assert names == (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + rest + ["opacity"]
                     + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
                     + [f"sem_{i}" for i in range(6)])
    assert all(p.val_dtype in ("f4", "float32") for p in ply["vertex"].properties)
    rows, degree = read_map_ply(path)
    assert degree == sh_degree
    want = store.all_rows()
    for name in FIELDS:
        assert torch.equal(rows.fields[name], want.fields[name]), name
    # the store loaded from the file holds every Gaussian in its dormant set (in blocks by ground
    # cell; its ids number them in the file's order)
    loaded = load_map(path)
    assert loaded.n_active == 0 and loaded.n_dormant == len(store)
    got = loaded.all_rows()
    in_file_order = torch.argsort(got.ids)
    for name in FIELDS:
        assert torch.equal(got.fields[name][in_file_order], want.fields[name])


def test_colour_and_opacity_conventions_in_the_ply(tmp_path):
    store = populated_store(0, n=200)
    save_map(tmp_path / "m.ply", store)
    v = PlyData.read(str(tmp_path / "m.ply"))["vertex"].data
    rows = store.all_rows()
    # f_dc is the SH DC term, opacity the logit, scales the log, rot = w x y z
    np.testing.assert_array_equal(v["f_dc_0"], rows.fields["sh_dc"][:, 0].numpy())
    np.testing.assert_array_equal(v["opacity"], rows.fields["opacity_logits"].numpy())
    np.testing.assert_array_equal(v["scale_2"], rows.fields["log_scales"][:, 2].numpy())
    np.testing.assert_array_equal(v["rot_0"], rows.fields["quats"][:, 0].numpy())
    np.testing.assert_array_equal(v["nx"], np.zeros(len(v), np.float32))


def test_plain_3dgs_ply_without_semantics_reads_with_zero_logits(tmp_path):
    n = 10
    props = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)] + [
        "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    arr = np.zeros(n, dtype=[(p, "<f4") for p in props])
    for i, p in enumerate(props):
        arr[p] = np.arange(n) + 100 * i
    PlyData([PlyElement.describe(arr, "vertex")], text=False, byte_order="<").write(str(tmp_path / "inria.ply"))
    rows, degree = read_map_ply(tmp_path / "inria.ply")
    assert degree == 3
    assert torch.equal(rows.fields["sem_logits"], torch.zeros(n, 6))
    # channel-major f_rest: coefficient k of channel c is f_rest_{c * 15 + k}
    r = props.index("f_rest_0")
    assert rows.fields["sh_rest"][0, 1, 2].item() == 100 * (r + 2 * 15 + 1)
    with pytest.raises(DatasetError):
        read_map_ply(tmp_path / "missing.ply")


def test_checkpoint_round_trip_restores_store_and_optimizer(tmp_path):
    a = populated_store(1)
    save_checkpoint(tmp_path / "ck.pt", {"store": a.state_dict()})
    b = GaussianStore(torch.device("cpu"), sh_degree=1, lrs=LRS, voxel_size_m=0.1)
    b.load_state_dict(load_checkpoint(tmp_path / "ck.pt")["store"])
    ra, rb = a.all_rows(), b.all_rows()
    assert torch.equal(ra.ids, rb.ids) and b.n_active == a.n_active and b.n_dormant == a.n_dormant
    for name in FIELDS:
        assert torch.equal(ra.fields[name], rb.fields[name])
    for name in a.trainable:
        assert torch.equal(ra.exp_avg[name], rb.exp_avg[name])
        assert torch.equal(ra.exp_avg_sq[name], rb.exp_avg_sq[name])
    assert a.adam_steps() == b.adam_steps() == {n: 2 for n in a.trainable}
    # and both continue identically
    gen = torch.Generator().manual_seed(9)
    grads = {n: torch.randn(a.active[n].shape, generator=gen) for n in a.trainable}
    for s in (a, b):
        s.zero_grad()
        for n in s.trainable:
            s.active[n].grad = grads[n].clone()
        s.step(torch.ones(s.n_active, dtype=torch.bool))
    for name in FIELDS:
        assert torch.equal(a.active[name].detach(), b.active[name].detach())


def _pose_looking_at_cloud():
    return np.eye(4)  # camera at the origin looking down +z, the cloud sits around z = 4 m


def test_render_from_saved_map_matches_the_live_store_and_a_direct_render(tmp_path):
    store = populated_store(0, n=4000)
    K = np.array([[100.0, 0, 80], [0, 100.0, 50], [0, 0, 1]])
    T = _pose_looking_at_cloud()
    live = render_pose(store, T, K, 160, 100, far=10.0)
    save_map(tmp_path / "m.ply", store)
    saved = render_pose(load_map(tmp_path / "m.ply"), T, K, 160, 100, far=10.0)
    np.testing.assert_array_equal(live.color, saved.color)
    np.testing.assert_array_equal(live.labels, saved.labels)
    assert live.alpha.max() > 0.5 and (live.labels != 0).any()
    # the frustum cull drops Gaussians but changes nothing in the image
    rows = store.all_rows()
    f = rows.fields
    direct = rasterize(f["means"], f["quats"], torch.exp(f["log_scales"]), torch.sigmoid(f["opacity_logits"]),
                       torch.clamp_min(0.5 + 0.28209479177387814 * f["sh_dc"], 0.0), f["sem_logits"],
                       torch.eye(4), torch.as_tensor(K, dtype=torch.float32), 160, 100, far=10.0)
    np.testing.assert_allclose(live.color, direct.color.numpy(), atol=1e-5)
    np.testing.assert_allclose(live.alpha, direct.alpha.numpy(), atol=1e-5)
    # depth slices composite to the single-pass image (early termination aside)
    sliced = render_pose(store, T, K, 160, 100, far=10.0, max_per_pass=500)
    assert sliced.n_passes > 1 and sliced.n_rendered == live.n_rendered
    np.testing.assert_allclose(sliced.color, live.color, atol=2e-3)
    np.testing.assert_allclose(sliced.alpha, live.alpha, atol=2e-3)
    # a camera looking away (the cloud's far tail aside, z < 0 is 0.4 % of it) culls nearly all
    away = np.diag([-1.0, 1.0, -1.0, 1.0])
    back = render_pose(store, away, K, 160, 100, far=10.0)
    assert back.n_rendered < 0.01 * len(store) < live.n_rendered


def test_sh_colours_reduce_to_the_dc_term_and_follow_the_inria_basis():
    from arborsplat_ti.mapping.sh import C0, C1, eval_colors, sh_basis
    gen = torch.Generator().manual_seed(2)
    dc = torch.randn(50, 3, generator=gen)
    means = torch.randn(50, 3, generator=gen) + torch.tensor([0.0, 0.0, 5.0])
    flat = eval_colors(dc, torch.zeros(50, 0, 3), means, torch.zeros(3))
    assert torch.allclose(flat, torch.clamp_min(0.5 + C0 * dc, 0.0))
    # zero higher-order coefficients change nothing; degree-1 basis is (-C1 y, C1 z, -C1 x)
    assert torch.allclose(eval_colors(dc, torch.zeros(50, 15, 3), means, torch.zeros(3)), flat, atol=1e-6)
    d = torch.nn.functional.normalize(means, dim=1)
    b = sh_basis(1, d)
    assert torch.allclose(b[:, 1:], torch.stack([-C1 * d[:, 1], C1 * d[:, 2], -C1 * d[:, 0]], 1))
    rest = torch.zeros(50, 3, 3)
    rest[:, 1, :] = 1.0                                   # the z-coefficient: colour grows with d_z
    c = eval_colors(dc, rest, means, torch.zeros(3))
    assert torch.allclose(c, torch.clamp_min(0.5 + C0 * dc + C1 * d[:, 2:3], 0.0), atol=1e-6)
