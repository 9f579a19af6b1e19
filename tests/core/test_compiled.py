"""The warm-up compiles every per-frame kernel through the real code paths, so a live daemon's first frame does
not compile anything."""

from __future__ import annotations


def test_warm_up_compiles_every_per_frame_kernel():
    from streamer.core import lips, methods, nmf, solve, stabilise
    from streamer.core.compiled import warm_up

    warm_up()
    kernels = {
        "projection": nmf._kl_project, "selective step": methods._selective_frame,
        "head fit": stabilise._clean_head_frame, "capture": stabilise.capture_into, "lip guard": lips._guard_lips,
        "solve targets": solve._hinge_targets, "Gauss-Newton": solve._gauss_newton,
        "gap filling split": methods._split_displacement,
    }
    not_compiled = [name for name, kernel in kernels.items() if not kernel.signatures]
    assert not not_compiled
