"""The warp ray caster on scenes with known images (a sphere and boxes seen head-on), and the contact sheet."""

import matplotlib.image
import numpy as np
import pytest
import torch
import trimesh

from aniformer.render import contact_sheet, render

BG = np.array([255, 255, 255])


def _mask(img):
    return (img != BG).any(-1)


def test_sphere_silhouette_is_the_analytic_disc():
    s = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    W = H = 128
    img = render(s.vertices + [3.0, -2.0, 1.0], s.faces, width=W, height=H, margin=0.1)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    m = _mask(img)
    r_px = 0.8 * W / 2                                   # the box [-1, 1] fills 1 - 2 margin of the image
    assert abs(m.sum() - np.pi * r_px ** 2) < 0.02 * np.pi * r_px ** 2
    ii, jj = np.nonzero(m)
    assert abs(ii.mean() + 0.5 - H / 2) < 0.5 and abs(jj.mean() + 0.5 - W / 2) < 0.5
    # every pixel whose centre lies 1 px inside the disc is a hit, every one 1 px outside is background
    yc, xc = np.mgrid[0:H, 0:W] + 0.5
    rad = np.hypot(xc - W / 2, yc - H / 2)
    assert m[rad < r_px - 1].all() and not m[rad > r_px + 1].any()


def test_lambert_shading_is_brightest_toward_the_light():
    s = trimesh.creation.icosphere(subdivisions=4)
    img = render(s.vertices, s.faces, width=96, height=96, ambient=0.2).astype(float).sum(-1)
    m = _mask(render(s.vertices, s.faces, width=96, height=96))
    img[~m] = np.nan
    i, j = np.unravel_index(np.nanargmax(img), img.shape)
    assert i < 48 and j < 48                             # the light is at the upper front-left
    # the darkest lit pixel is at the rim opposite the light, and no darker than the ambient term allows
    lo = np.nanmin(img)
    assert lo >= 0.2 * 3 * 255 * 0.75 - 3
    k, l = np.unravel_index(np.nanargmin(img), img.shape)
    assert k > 48 and l > 48


def test_box_head_on_and_from_the_side_and_winding_does_not_matter():
    box = trimesh.creation.box(extents=(2.0, 0.5, 0.5))
    front = _mask(render(box.vertices, box.faces, width=100, height=100, margin=0.1))
    rows, cols = np.nonzero(front.any(1))[0], np.nonzero(front.any(0))[0]
    assert abs(len(cols) - 80) <= 1 and abs(len(rows) - 20) <= 1             # 2 x 0.5 framed to 80 px wide
    assert abs(front.sum() - 80 * 20) <= 100
    side = _mask(render(box.vertices, box.faces, width=100, height=100, margin=0.1, azimuth=90))
    assert abs(side.sum() - 80 * 80) <= 200                                  # seen end-on: a 0.5 x 0.5 square
    flipped = render(box.vertices, box.faces[:, ::-1], width=100, height=100, margin=0.1)
    np.testing.assert_array_equal(flipped, render(box.vertices, box.faces, width=100, height=100, margin=0.1))
    # a fixed framing box: the same mesh at half the size covers a quarter of the pixels
    bounds = (np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]))
    big = _mask(render(box.vertices, box.faces, width=100, height=100, bounds=bounds)).sum()
    small = _mask(render(box.vertices * 0.5, box.faces, width=100, height=100, bounds=bounds)).sum()
    assert abs(small / big - 0.25) < 0.03


@pytest.mark.gpu
def test_render_on_cuda_matches_cpu():
    s = trimesh.creation.icosphere(subdivisions=3)
    cpu = render(s.vertices, s.faces, width=64, height=64).astype(int)
    gpu = render(s.vertices, s.faces, width=64, height=64, device="cuda").astype(int)
    assert (np.abs(cpu - gpu) > 1).mean() < 0.01          # float32 ray hits may differ by an ulp at silhouettes


def test_contact_sheet_column_framing_keeps_the_scale(tmp_path):
    """A column's meshes share one framing box: the half-size sphere of row 1 covers a quarter of row 0's pixels."""
    s = trimesh.creation.icosphere(subdivisions=3)
    rows = [[(s.vertices, s.faces)], [(s.vertices * 0.5, s.faces)]]
    cells = {}
    for framing in ("column", "cell"):
        path = contact_sheet(rows, tmp_path / f"{framing}.png", framing=framing, cell_inches=1.0, dpi=80,
                             width=80, height=80, margin=0.1)
        img = (matplotlib.image.imread(path)[..., :3] * 255).round()
        half = img.shape[0] // 2
        cells[framing] = [_mask(img[:half]).sum(), _mask(img[half:]).sum()]
    big, small = cells["column"]
    assert abs(small / big - 0.25) < 0.05
    big, small = cells["cell"]
    assert abs(small / big - 1.0) < 0.05


def test_render_accepts_torch_and_rejects_bad_shapes():
    s = trimesh.creation.icosphere(subdivisions=2)
    a = render(torch.tensor(s.vertices, dtype=torch.float32), torch.tensor(s.faces), width=32, height=24)
    assert a.shape == (24, 32, 3)
    with pytest.raises(ValueError, match="vertices"):
        render(np.zeros((4, 2)), s.faces)


def test_contact_sheet_writes_a_png_grid(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=2)
    img = render(s.vertices, s.faces, width=40, height=40)
    rows = [[img, (s.vertices, s.faces), img], [img, img, (s.vertices * 2, s.faces)]]
    path = contact_sheet(rows, tmp_path / "sub" / "sheet.png", titles=["driving", "target", "result"],
                         row_labels=["frame 0", "frame 1"], cell_inches=1.0, dpi=50, width=40, height=40)
    out = matplotlib.image.imread(path)
    assert out.shape[:2] == (100, 150)
    assert (out[..., :3] < 0.99).any()                  # something was drawn
    with pytest.raises(ValueError, match="framing"):
        contact_sheet(rows, tmp_path / "bad.png", framing="row")
    with pytest.raises(ValueError, match="every row needs 3 cells"):
        contact_sheet([[img, img, img], [img]], tmp_path / "bad.png")
    with pytest.raises(ValueError, match="titles"):
        contact_sheet([[img]], tmp_path / "bad.png", titles=["a", "b"])
