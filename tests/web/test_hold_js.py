"""streamer/web/hold.js, the page's copy of MeshChecker.hold_intact, run in a real headless Chromium on torn faces
of the project's rig: it gives the Python's faces, to a micrometre, and they are intact by the Python checker; what
it reports as held back is how far it moved a vertex."""

import json

import numpy as np
from blank_page import page_with_script
from live_helpers import REPO
from streamer import faces
from streamer.rigs import load_rig
from test_preview_browser import pytestmark  # noqa: F401  (the same browser, skipped alike)


def torn_faces(rig):
    """Faces the rig tears, after the lid guard: every channel at the top of its range (lids through the balls,
    the forehead folded), and the rest with one lid vertex pushed 1 mm into its eyeball."""
    checker = faces.skin_checker(rig)
    everything = faces.lid_guard(rig).apply(faces.deform(rig, rig.ranges[:, 1].copy()))
    centre, radius, lids = checker.balls[0][0], checker.balls[0][1], checker.balls[0][2]
    pushed = rig.vertices.copy()
    pushed[lids[0]] = centre + (pushed[lids[0]] - centre) * (radius - 1.0) / np.linalg.norm(pushed[lids[0]] - centre)
    return [everything, pushed]


def test_the_pages_hold_is_the_pythons(tmp_path):
    rig = load_rig()
    checker = faces.skin_checker(rig)
    cases = torn_faces(rig)
    assert all(checker.check(v).torn for v in cases)
    script = (REPO / "streamer" / "web" / "hold.js").read_text()
    with page_with_script(tmp_path, script) as (page, errors):
        page.evaluate("spec => { window.hold = makeSkinHold(spec.hold, Float64Array.from(spec.rest)); }",
                      {"hold": json.loads(json.dumps(checker.hold_spec())), "rest": rig.vertices.ravel().tolist()})
        for torn in cases:
            got = page.evaluate("v => { const out = Float64Array.from(v); const moved = hold.apply(out); "
                                "return {out: Array.from(out), moved}; }", torn.ravel().tolist())
            held_js = np.array(got["out"]).reshape(-1, 3)
            held_py = checker.hold_intact(torn)
            # What the page reports as held back: the largest distance the hold moved a vertex.
            assert abs(got["moved"] - np.linalg.norm(held_py - torn, axis=1).max()) < 1e-3
            assert not checker.check(held_js).torn
            assert np.abs(held_js - held_py).max() < 1e-3
            assert np.abs(held_js - torn).max() > 0.5          # it really moved something
        assert not errors


