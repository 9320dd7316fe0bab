"""The cone-search index of the bundled catalogs (:mod:`dzc.catalog.zones`) and its cache.

Outside authority: :class:`scipy.spatial.cKDTree` over the catalog's unit vectors (the index it replaces),
built here: every cone must give the very same set of stars, rim included.
"""

import subprocess
import sys
import zlib

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dzc.catalog import load_catalog, radec_to_unit, zones
from dzc.units import DEG

HIP2_ROWS = 117_955


@pytest.fixture(scope="module")
def hip2():
    return load_catalog("hip2")


@pytest.fixture(scope="module")
def gaia():
    return load_catalog("gaia-dr3")


def _units(cat):
    return radec_to_unit(np.asarray(cat.stars["ra_rad"]), np.asarray(cat.stars["dec_rad"]))


def _centers(rng, n):
    """Random centers: anywhere, near the poles, on and about RA = 0 / 2 pi."""
    out = []
    for k in range(n):
        dec = np.arcsin(rng.uniform(-1, 1))
        ra = rng.uniform(0, 2 * np.pi)
        if k % 4 == 1:
            dec = rng.choice([-1, 1]) * (np.pi / 2 - rng.uniform(0, 0.05))
        elif k % 4 == 2:
            ra = rng.choice([0.0, rng.uniform(0, 1e-3), 2 * np.pi - rng.uniform(0, 1e-3), np.nextafter(2 * np.pi, 0)])
        elif k % 4 == 3 and k % 8 == 3:
            dec = rng.choice([-np.pi / 2, np.pi / 2])
        out.append(radec_to_unit(np.array(ra), np.array(dec)))
    return out


def _rim_chord(rng, tree, units, center, chord):
    """A chord whose square is a star's squared distance: that star lies on the rim (the test is inclusive)."""
    near = tree.query_ball_point(center, chord)
    if not near:
        return chord
    d = units[near[rng.integers(len(near))]] - center
    return float(np.sqrt((d[0] ** 2 + d[1] ** 2) + d[2] ** 2))


@pytest.mark.parametrize("name, n", [("hip2", 3000), ("gaia-dr3", 1200)])
def test_cones_are_the_k_d_trees(name, n, request):
    """Every cone (radii 0.01 to 90 deg, poles, RA wrap, stars on the rim, centers off the unit sphere) holds
    the stars the k-d tree over the same unit vectors finds."""
    cat = request.getfixturevalue("hip2" if name == "hip2" else "gaia")
    units = _units(cat)
    tree = cKDTree(units)
    rng = np.random.default_rng(11)
    on_rim = 0
    for k, center in enumerate(_centers(rng, n)):
        chord = 2 * np.sin(10 ** rng.uniform(np.log10(0.01), np.log10(90)) * DEG / 2)
        if k % 3 == 0:
            chord = _rim_chord(rng, tree, units, center, chord)
            on_rim += 1
        if k % 10 == 5:
            center = center * (1 + rng.uniform(-1e-3, 1e-3))  # not a unit vector: the tree still answers
        got = cat._tree.query_ball_point(center, chord)
        want = tree.query_ball_point(center, chord)
        assert len(got) == len(set(got.tolist())), "a star twice"
        assert set(got.tolist()) == set(want), (k, center, chord)
    assert on_rim > n // 4


def test_catalog_cone_is_the_k_d_trees_brightest_first_ties_by_row(hip2):
    """``Catalog.cone``: the tree's stars for the radius, by magnitude, stars of equal magnitude by row."""
    units = _units(hip2)
    tree = cKDTree(units)
    mags = np.asarray(hip2.stars["mag"])
    rng = np.random.default_rng(5)
    ties = 0
    for center in _centers(rng, 400):
        radius = rng.uniform(0.3, 8.0) * DEG
        rows = np.sort(np.asarray(tree.query_ball_point(center, 2 * np.sin(radius / 2)), int))
        want = rows[np.lexsort((rows, mags[rows]))]
        got = hip2.cone(center, radius)
        assert got.tolist() == want.tolist()
        ties += len(rows) - len(np.unique(mags[rows]))
        limited = hip2.cone(center, radius, mag_limit=8.0)
        assert limited.tolist() == [i for i in want.tolist() if mags[i] <= 8.0]
    assert ties > 0  # the rule was put to work


def test_cone_imports_no_scipy():
    code = ("import sys, numpy as np, dzc.catalog as c; cat = c.load_catalog('hip2'); "
            "cat.cone(np.array([0.0, 0.0, 1.0]), 0.05); print([m for m in sys.modules if m.startswith('scipy')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"


# --------------------------------------------------------------------------- cache
def _index_arrays(index):
    return [index.zone_deg] + [np.asarray(a).tobytes() for a in (index.keys, index.units, index.rows)]


def _cones(cat, seed=4, n=60):
    rng = np.random.default_rng(seed)
    centers = rng.normal(size=(n, 3))
    centers /= np.linalg.norm(centers, axis=1, keepdims=True)
    return [cat.cone(c, r * DEG).tolist() for c, r in zip(centers, rng.uniform(0.3, 8.0, n))]


def test_index_cache_written_then_read_without_building(fresh_cache, monkeypatch):
    """The first load writes one index file (atomically), the second maps it without building: the same
    index, the same cones."""
    first = load_catalog("hip2")
    assert len(list(fresh_cache.glob("hip2-*.cones-*.bin"))) == 1 and not list(fresh_cache.glob(".*.tmp"))
    built = zones.build_index(np.asarray(first.stars["ra_rad"]), np.asarray(first.stars["dec_rad"]), _units(first))

    def no_build(*args, **kwargs):
        raise AssertionError("index built although its cache is valid")

    monkeypatch.setattr(zones, "build_index", no_build)
    load_catalog.cache_clear()
    second = load_catalog("hip2")
    assert _index_arrays(second._tree) == _index_arrays(built) == _index_arrays(first._tree)
    assert np.array_equal(second._tree.units, _units(second)[second._tree.rows])  # the tree's points, bit for bit
    assert _cones(second) == _cones(first)


def test_index_cache_replaces_the_k_d_tree_cache_of_the_same_stars(fresh_cache):
    load_catalog("hip2")
    (index,) = fresh_cache.glob("hip2-*.cones-*.bin")
    stem = index.name.split(".cones-")[0]
    old = [fresh_cache / f"{stem}.kdtree-1.17.1-0badcafe.bin", fresh_cache / f"{stem}.cones-v0-0badcafe.bin"]
    for p in old:
        p.write_bytes(b"an earlier cache")
    index.unlink()
    load_catalog.cache_clear()
    load_catalog("hip2")
    assert not any(p.exists() for p in old) and len(list(fresh_cache.glob("hip2-*.cones-*.bin"))) == 1


def _recrc(path, raw):
    """Write ``raw`` under the name its CRC-32 gives (damage a check on the CRC alone would not see)."""
    path.unlink()
    path = path.with_name(f"{path.name.rsplit('-', 1)[0]}-{zlib.crc32(bytes(raw)):08x}.bin")
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "flipped", "bad_row", "other_n", "bad_magic"])
def test_damaged_index_cache_is_rebuilt(fresh_cache, damage):
    """A file whose bytes do not match its CRC, or whose header or rows do not fit the stars (even with a
    matching CRC), is discarded and rebuilt: the cones come out as before."""
    want = _cones(load_catalog("hip2"))
    (cached,) = fresh_cache.glob("hip2-*.cones-*.bin")
    good = cached.read_bytes()
    raw = bytearray(good)
    n = HIP2_ROWS
    if damage == "garbage":
        cached.write_bytes(b"not an index" * 1000)
    elif damage == "truncated":
        cached.write_bytes(raw[: len(raw) // 2])
    elif damage == "empty":
        cached.write_bytes(b"")
    elif damage == "flipped":
        raw[len(raw) // 3] ^= 0x10  # one bit of a unit vector: only the CRC sees it
        cached.write_bytes(bytes(raw))
    elif damage == "bad_row":
        raw[-8:] = np.array([n + 5], "<i8").tobytes()
        _recrc(cached, raw)
    elif damage == "other_n":
        raw[8:16] = np.array([n - 1], "<i8").tobytes()
        _recrc(cached, raw)
    else:
        raw[:8] = b"12345678"
        _recrc(cached, raw)
    load_catalog.cache_clear()
    assert _cones(load_catalog("hip2")) == want
    (again,) = fresh_cache.glob("hip2-*.cones-*.bin")
    assert again.read_bytes() == good  # the build is deterministic: the file as it was
    load_catalog.cache_clear()
    assert _cones(load_catalog("hip2")) == want and again.exists()


def test_read_only_cache_dir_searches_uncached(fresh_cache, monkeypatch):
    """A cache directory that takes no new file: the index is built in memory, every load, the same cones."""
    want = _cones(load_catalog("hip2"))
    (cached,) = fresh_cache.glob("hip2-*.cones-*.bin")
    cached.unlink()

    def refuse(path, write):
        raise PermissionError(f"{path}: read-only")

    monkeypatch.setattr(zones, "atomic_write_with", refuse)
    for _ in range(2):
        load_catalog.cache_clear()
        assert _cones(load_catalog("hip2")) == want
        assert not list(fresh_cache.glob("hip2-*.cones-*.bin"))
