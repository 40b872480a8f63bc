"""The field of view's face flood fill equals the components of ``scipy.ndimage.label`` that
touch a face (what field_of_view computed before, issue 15), on random masks near the
percolation threshold (many components, long winding ones) and on a reconstruction circle."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import label

from xct2kg.detect._kernels import _face_flood
from xct2kg.detect.levels import field_of_view


def _by_label(const):
    lab, n = label(const)
    border = np.zeros(n + 1, bool)
    for f in (lab[0], lab[-1], lab[:, 0], lab[:, -1], lab[:, :, 0], lab[:, :, -1]):
        border[np.unique(f)] = True
    border[0] = False
    return border[lab]


@pytest.mark.parametrize("p", [0.2, 0.3, 0.32, 0.4, 0.7])
@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 1, 5), (17, 23, 29), (40, 41, 9)])
def test_flood_equals_label(p, shape):
    rng = np.random.default_rng(int(p * 100) + sum(shape))
    const = rng.random(shape) < p
    np.testing.assert_array_equal(_face_flood(const), _by_label(const))


def test_field_of_view_circle_with_inner_constant_pocket():
    """Outside a circle the reconstruction is 0; a pocket of 0 inside the volume (not
    connected to a face) is no part of the outside."""
    n = (20, 48, 48)
    z, y, x = np.meshgrid(*[np.arange(m) for m in n], indexing="ij")
    vol = (1000 + (7 * x + 13 * y + 3 * z) % 50).astype(np.uint16)
    r2 = (y - 23.5) ** 2 + (x - 23.5) ** 2
    vol[:, r2[0] > 22.0 ** 2] = 0
    vol[8:11, 20:24, 20:24] = 0  # an inner pocket
    out = field_of_view(vol)
    np.testing.assert_array_equal(out, _by_label(vol == 0))
    assert out.sum() == n[0] * int((r2[0] > 22.0 ** 2).sum())
