"""The on-disk point store against numpy filters of the points appended (stereo.io.pointstore)."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import InputError, InputFileError
from stereo.io.pointstore import PointStore

X0, Y0 = 512_340.0, 4_203_120.0


def chunks(seed=0, n_chunks=7, n=3000):
    """Chunks of points over a 230 x 170 m area, each chunk a patch of its own (as
    an image tile's), some on block edges and corners exactly."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_chunks):
        centre = rng.uniform([0, 0], [230, 170])
        xy = np.clip(centre + rng.normal(0, 40, (n, 2)), [0, 0], [230, 170])
        xy[:50] = np.round(xy[:50] / 25.0) * 25.0  # on the 25 m lattice of the blocks
        xyz = np.column_stack([X0 + xy[:, 0], Y0 + xy[:, 1], 2000 + rng.normal(0, 30, n)])
        out.append((xyz, rng.random(n).astype(np.float32), rng.random(n) < 0.6, np.full(n, k, np.int16)))
    return out


def test_read_box_is_a_filter_of_every_point_across_blocks_in_any_order(tmp_path):
    parts = chunks()
    order = [4, 0, 6, 2, 1, 5, 3]
    every = [np.concatenate([p[i] for p in parts]) for i in range(4)]
    # A buffer of ~100 kB: the chunks are flushed in several pieces, between reads too.
    with PointStore(tmp_path / "points", 25.0, buffer_bytes=100_000) as store:
        for k in order:
            xyz, sigma, reliable, chunk = parts[k]
            store.append(xyz, sigma=sigma, reliable=reliable, chunk=chunk)
        assert store.count == sum(len(p[0]) for p in parts)
        lo, hi = every[0][:, :2].min(axis=0), every[0][:, :2].max(axis=0)
        assert store.bounds == (lo[0], lo[1], hi[0], hi[1])
        assert store.fields == {"sigma": np.float32, "reliable": np.bool_, "chunk": np.int16}
        assert len(list((tmp_path / "points").iterdir())) > 40  # the points are spread over many block files
        boxes = [(X0, Y0, X0 + 230, Y0 + 170), (X0 + 25, Y0 + 50, X0 + 75, Y0 + 100),  # block edges exactly
                 (X0 + 13.2, Y0 + 91.7, X0 + 171.9, Y0 + 92.3), (X0 + 60, Y0 + 60, X0 + 60, Y0 + 60),
                 (X0 - 100, Y0 - 100, X0 - 10, Y0 - 10)]
        for box in boxes:
            xyz, fields = store.read_box(*box)
            x, y = every[0][:, 0], every[0][:, 1]
            inside = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
            # The same points (xyz and fields together), in some order.
            got = np.column_stack([xyz, fields["sigma"], fields["reliable"], fields["chunk"]])
            want = np.column_stack([every[0][inside], every[1][inside], every[2][inside], every[3][inside]])
            assert got.shape == want.shape
            np.testing.assert_array_equal(got[np.lexsort(got.T)], want[np.lexsort(want.T)])
            assert fields["sigma"].dtype == np.float32 and fields["reliable"].dtype == np.bool_
        assert inside.sum() == 0 and len(xyz) == 0
        # More points after a read go to the same blocks.
        store.append(parts[0][0][:10] + [0.5, 0.5, 0], sigma=np.zeros(10), reliable=np.ones(10, bool),
                     chunk=np.zeros(10, np.int16))
        assert len(store.read_box(*store.bounds)[0]) == store.count == len(every[0]) + 10
    assert not (tmp_path / "points").exists()


def test_bad_fields_are_input_errors_and_the_folder_is_the_stores_own(tmp_path):
    xyz = np.column_stack([np.arange(5.0), np.arange(5.0), np.zeros(5)])
    (tmp_path / "mine").mkdir()
    with pytest.raises(InputFileError, match="mine: already exists; the point store makes a folder of its own"):
        PointStore(tmp_path / "mine", 10.0)
    with pytest.raises(InputError, match="block_m must be a positive number of metres, got 0"):
        PointStore(tmp_path / "s", 0)
    with PointStore(tmp_path / "s", 10.0) as store:
        with pytest.raises(InputError, match=r"sigma: expected shape \(5,\) \(one value per point\), got \(4,\)"):
            store.append(xyz, sigma=np.zeros(4))
        with pytest.raises(InputError, match=r"expected an \(N, 3\) array, got shape \(5, 2\)"):
            store.append(xyz[:, :2], sigma=np.zeros(5))
        with pytest.raises(InputError, match="1 of 5 points have NaN"):
            store.append(np.where(np.arange(15).reshape(5, 3) == 4, np.nan, xyz), sigma=np.zeros(5))
        with pytest.raises(InputError, match="name: expected numbers or booleans, got <U1"):
            store.append(xyz, name=np.array(list("abcde")))
        store.append(xyz, sigma=np.zeros(5, np.float32), flag=np.ones(5, bool))
        with pytest.raises(InputError, match=r"expected the fields \['sigma', 'flag'\] of the first append, got \[\]"):
            store.append(xyz)
        with pytest.raises(InputError, match="flag: float64 does not cast to the store's bool"):
            store.append(xyz, sigma=np.zeros(5), flag=np.zeros(5))
        with pytest.raises(InputError, match="expected finite x_min <= x_max"):
            store.read_box(10, 0, 0, 10)
        assert store.count == 5 and len(store.read_box(-1, -1, 10, 10)[0]) == 5
    with pytest.raises(InputError, match="the store in .* is closed"):
        store.append(xyz, sigma=np.zeros(5), flag=np.ones(5, bool))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_an_empty_store_has_no_bounds_and_reads_nothing(tmp_path):
    with PointStore(tmp_path / "s", 5.0) as store:
        assert store.count == 0 and store.bounds is None and store.fields == {}
        xyz, fields = store.read_box(0, 0, 1, 1)
        assert xyz.shape == (0, 3) and fields == {}
