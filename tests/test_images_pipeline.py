"""From rendered FITS frames to identified stars (issue 4): images agree with the true star lists."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dzc.cycle import CycleInput, FrameInput, solve_cycle
from dzc.io.load import load_cycle
from dzc.simulate import CycleSpec, simulate_cycle
from dzc.simulate.images import ImageSpec, write_images
from dzc.units import PX


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("images")
    sim = simulate_cycle(CycleSpec(n_frames=4, rotations_deg=(0.0, 90.0, 180.0, 270.0), tilt_max_arcsec=5.0,
                                   centroid_noise_px=0.0, seed=41))
    manifest = write_images(sim, out, ImageSpec(hot_pixels=40, cosmic_rays=10, cloudy_positions=(4,), seed=41))
    return sim, manifest


def test_identification_from_images_matches_true_star_lists(rendered):
    sim, manifest = rendered
    truth_frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.true_xy_px[f.true_id > 0],
                                    f.flux[f.true_id > 0], f.tilt_arcsec) for f in sim.frames)
    truth_cycle = CycleInput(sim.manifest_site, sim.camera, truth_frames)
    from_truth = solve_cycle(truth_cycle, "common")
    cycle, _m, io_stats = load_cycle(manifest)
    assert io_stats["n_images"] == 4 and io_stats["detect_ms"] > 0
    from_images = solve_cycle(cycle, "common")
    artefacts = {a["position"]: a for a in json.loads((manifest.parent / "artefacts.json").read_text())}
    for k in range(3):  # frame 4 is behind clouds
        img, ref, fin = from_images.frames[k], from_truth.frames[k], cycle.frames[k]
        assert img.status == "identified" and ref.status == "identified"
        ids_img = set(img.ids[img.ids != 0].tolist())
        ids_ref = set(ref.ids[ref.ids != 0].tolist())
        assert ids_img <= ids_ref  # nothing the true star list does not give
        assert len(ids_img) >= 0.95 * len(ids_ref)
        # every identified detection sits on its star's true position
        fr = sim.frames[k]
        true_pos = {int(i): xy for i, xy in zip(fr.true_id, fr.true_xy_px) if i}
        got = np.nonzero(img.ids)[0]
        err = np.array([fin.xy_px[d] - true_pos[int(img.ids[d])] for d in got])
        assert np.sqrt(np.mean(np.sum(err**2, axis=1))) <= 0.1 * PX
        # no hot pixel or cosmic ray gets a catalog id
        junk = np.array(artefacts[fr.position]["hot_pixels"] + artefacts[fr.position]["cosmic_rays"], float)
        if len(junk):
            d = np.hypot(*(fin.xy_px[got][:, None, :] - junk[None, :, :]).transpose(2, 0, 1))
            near_junk = d.min(axis=1) < 2.0
            for i in np.nonzero(near_junk)[0]:  # allowed only where a real star is there too
                assert np.hypot(*err[i]) < 0.5
    cloudy = from_images.frames[3]
    assert cloudy.status == "failed" and cloudy.reason


@pytest.mark.parametrize("threads", ["1", "0"], ids=["threads", "forked-processes"])
def test_frames_detected_in_parallel_equal_the_serial_loop(rendered, monkeypatch, threads):
    """Frames read and detected on several threads, or on forked processes and this one (each into
    its reused frame buffer) give what one worker and a direct ``detect_stars`` on a fresh read give,
    bit for bit and in order."""
    from dzc.detection import detect_stars
    from dzc.io.fits import read_fits_image
    from dzc.io.load import THREADS_ENV, WORKERS_ENV, ImageReading

    monkeypatch.setenv(THREADS_ENV, threads)
    # a thread an earlier test left running would turn the fork off; this test is about the results
    monkeypatch.setattr("dzc.io.load.threading.active_count", lambda: 1)
    _sim, manifest = rendered
    from dzc.io.manifest import load_manifest

    m = load_manifest(manifest)
    monkeypatch.setenv(WORKERS_ENV, "3")
    reading = ImageReading(m)
    kinds = (reading._threads is not None, reading._forked is not None)
    reading.close()
    assert kinds == ((True, False) if threads == "1" else (False, True))
    runs, notes = {}, {}
    for workers in ("1", "3"):
        monkeypatch.setenv(WORKERS_ENV, workers)
        notes[workers] = []
        cycle, _m, stats = load_cycle(manifest, progress=notes[workers].append)
        assert stats["detect_workers"] == int(workers)
        runs[workers] = cycle.frames
    # every frame's note once (in the order they were done)
    assert sorted(notes["3"]) == sorted(notes["1"]) == sorted(f"frame {f.position}" for f in _m.frames)
    for one, many in zip(runs["1"], runs["3"], strict=True):
        assert (one.position, one.failure, one.time_utc) == (many.position, many.failure, many.time_utc)
        np.testing.assert_array_equal(one.xy_px, many.xy_px, strict=True)
        np.testing.assert_array_equal(one.flux, many.flux, strict=True)
        np.testing.assert_array_equal(one.xy_err_px, many.xy_err_px, strict=True)
    entries = {e.position: e for e in _m.frames}
    first = runs["3"][0]
    det = detect_stars(read_fits_image(entries[first.position].image_path).data).reliable()
    np.testing.assert_array_equal(first.xy_px, det.xy_px)
