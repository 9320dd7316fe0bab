"""Non-square sensors through identification, the common-star cycle and positioning (issue 11).

Checked against the simulation's truth: the catalog id of every detection and the deflection built
in. A tall sensor turned by 90 deg keeps only a square of its short side, so the anchor a frame is
predicted from is the one with the most stars predicted onto the sensor (not the nearest turn): a
fallback is allowed only where the truth leaves too few stars common with every anchor.
"""

from __future__ import annotations

import numpy as np
import pytest

from dzc.cycle import CycleConfig, CycleInput, FrameInput, solve_cycle
from dzc.positioning import position_cycle
from dzc.simulate import CycleSpec, simulate_cycle

SENSORS = [  # (width, height, focal length mm): a tall and a wide 2:1 sensor, a small 3:2 one
    (2048, 4096, 600.0),
    (4096, 2048, 600.0),
    (1530, 1020, 200.0),
]


SEED, TILT, OFFSET = 1, 8.0, (0.0, 0.0)  # the old fixed 1500 px lever fell back on the tall sensor here


def cycle_input(sim) -> CycleInput:
    frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec)
                   for f in sim.frames)
    return CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=sim.spec.mag_limit)


@pytest.fixture(scope="module", params=SENSORS, ids=lambda s: f"{s[0]}x{s[1]}")
def solved(request):
    width, height, focal = request.param
    sim = simulate_cycle(CycleSpec(seed=SEED, width_px=width, height_px=height, focal_length_mm=focal,
                                   tilt_max_arcsec=TILT, principal_offset_px=OFFSET))
    cyc = cycle_input(sim)
    return sim, cyc, {mode: solve_cycle(cyc, mode) for mode in ("independent", "common")}


def _wrong_and_found(sim, result) -> tuple[int, float]:
    wrong = right = n_true = 0
    for fr, res in zip(sim.frames, result.frames):
        got = res.ids != 0
        wrong += int((res.ids[got] != fr.true_id[got]).sum())
        right += int((res.ids[got] == fr.true_id[got]).sum())
        n_true += int((fr.true_id > 0).sum())
    return wrong, right / n_true


def test_the_camera_is_the_sensor(solved):
    sim, cyc, _ = solved
    w, h = sim.spec.width_px, sim.spec.height_px
    assert (cyc.camera.width_px, cyc.camera.height_px) == (w, h)
    for fr in sim.frames:  # detections span the sensor's own extent in x and y
        assert fr.xy_px[:, 0].max() > 0.8 * (w - 1) or fr.xy_px[:, 0].min() < 0.2 * (w - 1)
        assert np.all((fr.xy_px >= -0.5) & (fr.xy_px <= np.array([w, h]) - 0.5))


def test_every_frame_is_identified_on_its_own(solved):
    sim, _cyc, results = solved
    res = results["independent"]
    assert res.stats["n_frames_identified"] == len(sim.frames)
    wrong, found = _wrong_and_found(sim, res)
    assert wrong == 0 and found >= 0.95


def test_common_star_cycle_falls_back_only_where_no_anchor_shares_enough_stars(solved):
    sim, _cyc, results = solved
    res = results["common"]
    wrong, found = _wrong_and_found(sim, res)
    assert wrong == 0 and found >= 0.95
    assert res.stats["n_frames_identified"] == len(sim.frames)
    truth = {fr.position: set(fr.true_id[fr.true_id > 0].tolist()) for fr in sim.frames}
    need = CycleConfig().min_common
    for r in res.frames:
        if r.position in res.anchors:
            continue
        shared = max(len(truth[r.position] & truth[a]) for a in res.anchors)
        if "fallback_reason" in r.stats:
            assert shared < need + 2, (r.position, shared, r.stats["fallback_reason"])
        else:
            assert r.anchor in res.anchors and r.stats["n_common"] >= need
    assert res.stats["n_common"] > 0.4 * res.stats["n_identified_stars"]  # most frames by common stars


def test_positioning_recovers_the_deflection(solved):
    sim, cyc, results = solved
    st = position_cycle(cyc, results["common"])
    assert st and st.quality == "ok", getattr(st, "warnings", st)
    xi, eta = sim.spec.deflection_arcsec
    assert abs(st.xi_arcsec - xi) < 5 * st.xi_sigma_arcsec + 0.05
    assert abs(st.eta_arcsec - eta) < 5 * st.eta_sigma_arcsec + 0.05
    assert st.n_frames == len(sim.frames)
    # the offset that turns with the camera: the principal point's, as built in
    assert st.offset.estimated
    assert abs(st.offset.x_px - OFFSET[0]) < 5 * st.offset.sigma_x_px + 1.0
    assert abs(st.offset.y_px - OFFSET[1]) < 5 * st.offset.sigma_y_px + 1.0
