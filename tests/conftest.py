"""Shared fixtures: the reference data folder, and small synthetic takes whose answers are known by construction.

A synthetic take is a face in its own head frame (a rest pose plus a few expression patterns of the non-skull
markers, switched on by smooth activations) seen through a known rigid head motion. The head holds still at pose
P0 = (R0, t0) during the opening rest stretch, so a calibration whose neutral comes from that stretch has the head
frame of P0: stabilised frames should come back as ``expected_head`` = R0 head + t0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from streamer.core.take import Take

REPO = Path(__file__).resolve().parents[1]
#: Reference data copied into the repository (tests/data/README.md names each source and licence).
REFERENCE_DATA = REPO / "tests" / "data"
ANIMFACE = REFERENCE_DATA / "animface"


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile (or load from numba's cache) the per-frame kernels once, before any test: on a fresh clone that is
    about a minute, and the daemons the tests start would otherwise each compile them on their first frame."""
    from streamer.core.compiled import warm_up

    warm_up()


@pytest.fixture(scope="session")
def reference_data() -> Path:
    """The reference data folder, part of the repository: a missing file there fails the test that reads it."""
    return REFERENCE_DATA


@pytest.fixture(scope="session")
def animface(reference_data) -> Path:
    """The AnimFace takes (JawMoCap, CheeksMoCap as .c3d and .trc)."""
    return reference_data / "animface"


def rotation_about(axis, degrees: float) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about ``axis`` (Rodrigues' formula, written out here on purpose)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    a = np.radians(degrees)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(a) * k + (1.0 - np.cos(a)) * (k @ k)


@dataclass(frozen=True, eq=False)
class SyntheticTake:
    """A take with its answers.

    Attributes:
        take: the capture-space take (head motion, optional noise and gaps).
        head_truth: (T, K, 3) noise-free face in its own head frame (rest + deformation), no gaps.
        rotations, translations: (T, 3, 3), (T, 3) the head pose: capture = R @ head + t.
        skull: (S,) indices of the skull-rigid markers.
        rest: (K, 3) the rest face in its own head frame.
        rest_window: (start, end) frames of the opening rest stretch (head still at P0, no deformation).
        patterns: (J, K, 3) expression displacement patterns (zero on the skull).
        activations: (T, J) their non-negative activations.
    """

    take: Take
    head_truth: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    skull: np.ndarray
    rest: np.ndarray
    rest_window: tuple[int, int]
    patterns: np.ndarray
    activations: np.ndarray

    @property
    def expected_head(self) -> np.ndarray:
        """(T, K, 3) the face in the head frame of the rest stretch's pose P0 (what stabilisation should give)."""
        r0, t0 = self.rotations[0], self.translations[0]
        return self.head_truth @ r0.T + t0

    @property
    def expected_neutral(self) -> np.ndarray:
        """(K, 3) the rest face in P0's head frame."""
        r0, t0 = self.rotations[0], self.translations[0]
        return self.rest @ r0.T + t0


SKULL_POSITIONS = np.array([[-42.0, 62.0, 70.0], [41.0, 60.0, 71.0], [0.0, 74.0, 82.0], [0.0, 28.0, 96.0]])


def make_synthetic_take(
    n_frames: int = 300,
    *,
    n_face: int = 14,
    rest: int = 40,
    rate: float = 60.0,
    head_motion: bool = True,
    noise: float = 0.0,
    gaps: bool = False,
    seed: int = 0,
    units: str = "mm",
    names_prefix: str = "M",
) -> SyntheticTake:
    """A face of 4 skull markers and ``n_face`` deforming ones, in mm, with the answers.

    Three expression patterns (a jaw-like drop of the lower face, a smile-like spread, a brow raise) are switched
    on by smooth bumps after ``rest`` still frames. The head holds still at a non-trivial pose P0 during the rest
    stretch, then turns by up to ~8 degrees and drifts by up to ~12 mm. With ``gaps``, face markers drop out in
    short runs, one skull marker hides for a while and for a few frames only two skull markers are seen.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)
    skull = np.arange(4)
    x = rng.uniform(-48.0, 48.0, n_face)
    y = rng.uniform(-70.0, 35.0, n_face)
    z = 95.0 - 0.012 * x**2 - 0.004 * (y + 10.0) ** 2 + rng.uniform(-3.0, 3.0, n_face)
    rest_face = np.concatenate([SKULL_POSITIONS, np.stack([x, y, z], axis=1)])
    k = rest_face.shape[0]

    patterns = np.zeros((3, k, 3))
    face = np.arange(4, k)
    lower = np.clip((10.0 - y) / 80.0, 0.0, None)  # jaw: the lower the marker, the more it drops
    patterns[0, face, 1] = -22.0 * lower
    patterns[0, face, 2] = -5.0 * lower
    mouth = np.exp(-((y + 30.0) ** 2) / 600.0)  # smile: mouth area spreads sideways and up
    patterns[1, face, 0] = 9.0 * np.sign(x) * mouth
    patterns[1, face, 1] = 5.0 * mouth
    brow = np.clip((y - 5.0) / 30.0, 0.0, None)  # brows: upper face up
    patterns[2, face, 1] = 8.0 * brow
    patterns[2, face, 2] = 1.5 * brow
    patterns[:, face] += rng.normal(0.0, 0.4, (3, face.size, 3))  # no two markers move alike

    activations = np.zeros((n_frames, 3))
    live = t >= rest
    for j in range(3):
        for _ in range(max(1, (n_frames - rest) // 90)):
            centre = rng.uniform(rest + 15, max(rest + 16, n_frames - 10))
            width = rng.uniform(12.0, 30.0)
            amplitude = rng.uniform(0.5, 1.0)
            phase = np.clip((t - centre) / width, -1.0, 1.0)
            activations[:, j] += amplitude * np.cos(0.5 * np.pi * phase) ** 2 * (np.abs(phase) < 1)
    activations[~live] = 0.0
    head_truth = rest_face + np.einsum("tj,jkc->tkc", activations, patterns)

    r0 = rotation_about([0.3, 1.0, 0.2], 6.0)
    t0 = np.array([4.0, -3.0, 7.0])
    rotations = np.tile(r0, (n_frames, 1, 1))
    translations = np.tile(t0, (n_frames, 1))
    if head_motion:
        s = np.clip((t - rest) / max(1, n_frames - rest), 0.0, 1.0)
        ramp = 0.5 - 0.5 * np.cos(np.pi * s)  # starts at 0 with zero velocity
        for i in np.flatnonzero(live):
            turn = rotation_about([1.0, 0.0, 0.0], 5.0 * np.sin(2 * np.pi * 1.3 * s[i]) * ramp[i] * 1.5) @ \
                rotation_about([0.0, 1.0, 0.0], 8.0 * ramp[i]) @ rotation_about([0.0, 0.0, 1.0], -4.0 * ramp[i])
            rotations[i] = turn @ r0
            translations[i] = t0 + np.array([12.0, -6.0, 9.0]) * ramp[i]
    frames = np.einsum("tij,tkj->tki", rotations, head_truth) + translations[:, None, :]
    if noise:
        frames = frames + rng.normal(0.0, noise, frames.shape)
    if gaps:
        frames = frames.copy()
        for marker in face:
            for _ in range(2):
                start = int(rng.integers(rest + 1, n_frames - 8))
                frames[start : start + int(rng.integers(2, 7)), marker] = np.nan
        hide = slice(rest + 20, rest + 50)
        frames[hide, 2] = np.nan  # one skull marker hidden: three are left
        two = slice(rest + 60, rest + 64)
        frames[two, 0:2] = np.nan  # only two skull markers: the previous pose must be kept
    names = tuple(f"{names_prefix}{i:02d}" for i in range(k))
    take = Take(markers=names, frames=frames, rate=rate, units="mm")
    if units != "mm":
        take = take.in_units(units)
    return SyntheticTake(
        take=take, head_truth=head_truth, rotations=rotations, translations=translations, skull=skull,
        rest=rest_face, rest_window=(0, rest), patterns=patterns, activations=activations,
    )


@pytest.fixture
def synthetic_take():
    """The builder :func:`make_synthetic_take` (call it with the options a test needs)."""
    return make_synthetic_take


def far_outside(frames: np.ndarray) -> np.ndarray:
    """Frames far beyond any calibration range: the face blown up 2.5x about its centre, turned 35 degrees and
    moved 400 mm off (after a per-row offset fitted to the calibration, many coordinates go negative)."""
    centre = np.nanmean(frames, axis=(0, 1))
    turn = rotation_about([0.2, 1.0, -0.4], 35.0)
    return ((frames - centre) * 2.5) @ turn.T + centre + np.array([-400.0, 250.0, -300.0])


@pytest.fixture
def outside():
    """The transform :func:`far_outside`."""
    return far_outside


def kl_objective(x: np.ndarray, approx: np.ndarray) -> float:
    """Generalised KL divergence written out here: sum x log(x / a) - x + a, with 0 log 0 = 0."""
    x = np.asarray(x, dtype=np.float64)
    a = np.asarray(approx, dtype=np.float64)
    pos = x > 0
    return float(np.sum(x[pos] * np.log(x[pos] / a[pos])) - x.sum() + a.sum())


def lbfgsb_projection(basis: np.ndarray, f: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """argmin over e >= 0 of D(f || B e) by scipy's L-BFGS-B at very tight tolerances: an independent solver.

    Minimises sum(B e) - f . log(B e) (D up to a constant), gradient B^T (1 - f / B e).
    """
    from scipy.optimize import minimize

    basis = np.asarray(basis, dtype=np.float64)
    f = np.asarray(f, dtype=np.float64)
    col = basis.sum(axis=0)
    pos = f > 0
    bp, fp = basis[pos], f[pos]

    def fun(e):
        y = np.maximum(bp @ e, 1e-300)
        q = fp / y
        return float(col @ e - fp @ np.log(y)), col - q @ bp

    if start is None:
        start = np.full(basis.shape[1], f.sum() / max(col.sum(), 1e-300))
    x = np.maximum(np.asarray(start, dtype=np.float64), 1e-12)
    for _ in range(3):  # restarts clear L-BFGS-B's memory; each one tightens further
        res = minimize(fun, x, jac=True, method="L-BFGS-B", bounds=[(0.0, None)] * basis.shape[1],
                       options={"ftol": 1e-16, "gtol": 1e-13, "maxiter": 20000, "maxcor": 30})
        x = res.x
    return x


@pytest.fixture
def lbfgsb():
    """The independent projection :func:`lbfgsb_projection`."""
    return lbfgsb_projection


def kabsch_reference(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An independent rigid fit (Horn's quaternion method): R, t minimising sum |R s + t - target|^2."""
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    s = (source - cs).T @ (target - ct)  # S_ab = sum source_a target_b
    sxx, sxy, sxz = s[0]
    syx, syy, syz = s[1]
    szx, szy, szz = s[2]
    n = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ])
    w, v = np.linalg.eigh(n)
    q0, qx, qy, qz = v[:, np.argmax(w)]
    r = np.array([
        [q0 * q0 + qx * qx - qy * qy - qz * qz, 2 * (qx * qy - q0 * qz), 2 * (qx * qz + q0 * qy)],
        [2 * (qy * qx + q0 * qz), q0 * q0 - qx * qx + qy * qy - qz * qz, 2 * (qy * qz - q0 * qx)],
        [2 * (qz * qx - q0 * qy), 2 * (qz * qy + q0 * qx), q0 * q0 - qx * qx - qy * qy + qz * qz],
    ])
    return r, ct - r @ cs


@pytest.fixture
def horn():
    """The independent rigid fit :func:`kabsch_reference`."""
    return kabsch_reference


# ------------------------------------------------------------------------------------------ real takes, C3D
def read_c3d_points(path) -> tuple[np.ndarray, list[str], dict]:
    """(T, K, 3) points (NaN where missing), labels and the parsed file, read by ezc3d: an independent reader."""
    import ezc3d  # a test dependency: the independent C3D reader
    c = ezc3d.c3d(str(path))
    labels = list(c["parameters"]["POINT"]["LABELS"]["value"])
    index = 2
    while f"LABELS{index}" in c["parameters"]["POINT"]:
        labels += list(c["parameters"]["POINT"][f"LABELS{index}"]["value"])
        index += 1
    points = np.asarray(c["data"]["points"][:3], dtype=np.float64).transpose(2, 1, 0)
    residuals = np.asarray(c["data"]["meta_points"]["residuals"][0]).T  # (T, K)
    points[residuals < 0] = np.nan
    return points, labels[: points.shape[1]], c


@pytest.fixture(scope="session")
def animface_excerpts(animface, tmp_path_factory):
    """Short C3D excerpts of the AnimFace takes (first 300 frames), and one of Jaw with gaps: a dict of paths.

    Written with the project's C3D writer (tests/formats/test_c3d.py checks it against ezc3d)."""
    from streamer.formats.takes import read_take, write_take

    folder = tmp_path_factory.mktemp("animface-excerpts")
    paths = {}
    for name in ("Jaw", "Cheeks"):
        take = read_take(animface / f"{name}MoCap.c3d")
        paths[name] = folder / f"{name.lower()}300.c3d"
        write_take(take.slice(0, 300), paths[name])
    jaw = read_take(animface / "JawMoCap.c3d").slice(0, 300)
    frames = jaw.frames.copy()
    frames[100:120, 30] = np.nan  # a mouth marker hidden for a third of a second
    frames[200:203, :] = np.nan  # three frames with nothing at all
    frames[150:160, jaw.markers.index("ForeHead_R")] = np.nan  # a skull marker hidden
    paths["JawGaps"] = folder / "jaw300-gaps.c3d"
    write_take(jaw.replace(frames=frames), paths["JawGaps"])
    return paths


@pytest.fixture
def cli(capsys):
    """Run ``streamer ARGS...`` in this process: returns (exit code, stdout, stderr)."""
    from streamer.cli import main

    def run(*argv):
        capsys.readouterr()
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:  # argparse's own errors
            code = exc.code
        out, err = capsys.readouterr()
        return code, out, err

    return run


STREAMER = REPO / ".venv" / "bin" / "streamer"


@pytest.fixture(scope="session")
def streamer_process():
    """Run ``.venv/bin/streamer ARGS...`` as a subprocess: returns the CompletedProcess (text)."""
    import os
    import subprocess
    import sys

    def run(*argv, cwd=None):
        command = [str(STREAMER)] if STREAMER.exists() else [sys.executable, "-m", "streamer"]
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
        return subprocess.run(command + [str(a) for a in argv], capture_output=True, text=True, timeout=300,
                              cwd=cwd, env=env)

    return run


def markdown_table(text, after):
    """The first Markdown table after the line ``after``, as a list of {column: cell} dicts."""
    lines = text.splitlines()
    start = lines.index(after) + 1
    while not lines[start].startswith("|"):
        start += 1
    header = [c.strip() for c in lines[start].strip("|").split("|")]
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append(dict(zip(header, (c.strip() for c in line.strip("|").split("|")))))
    return rows


def mouth_neutral() -> np.ndarray:
    """Neutral mouth: upper lip markers (0 centre, 1 left, 2 right) above lower (3 right, 4 centre, 5 left), y up,
    and a forehead marker (6)."""
    return np.array([
        [0.0, 10, 5], [20, 9, 3], [-20, 9, 3],
        [-19, -8, 2], [1, -10, 4], [21, -8, 2],
        [0, 60, -20],
    ])
