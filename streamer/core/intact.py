"""Contractions that describe an intact face: the solve's result scaled back where the rig would tear.

The rig's ranges keep each channel alone inside what leaves the face intact (``tools/build_rig.py``), but several
channels together can still fold or tear the skin where none alone does. A picture holds such a face back vertex by
vertex (:meth:`~streamer.core.meshcheck.MeshChecker.hold_intact`); an engine that receives the contractions has
no such hold, so :class:`IntactLimiter` makes the contractions themselves intact: where the rig deformed by them
(and the lid guard after it) has a faulty element by the hold's bounds, the channels that move the faulty part are
cut back toward rest, each in proportion to how far it can move that part, by the one fraction nearest to 1 that
leaves the face intact, and the channels that do not reach it are left as solved; a channel that reaches the
whole lower face (the jaw), which the rounds may take to rest for another channel's fault, is then given back as
much of its way as leaves the face intact (:class:`IntactSolver` can
then solve the frame again within the narrowed box, so that the other channels make up on the markers for what
the cut took; measured, and off by default: it makes the contractions jump).
Intact contractions pass through unchanged (the same array), so a take that never tears is solved exactly as
without the limiter.

Pure: arrays in, arrays out; the rig's deformation is a function handed in (the pictures' own, so that what is
checked is what is drawn).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from streamer.core.meshcheck import MeshChecker
from streamer.core.solve import ContractionSolver

#: Rounds of scaling back: each cuts the channels that move the faulty part of the face in that round, each by
#: its share. After them, whatever is still torn is scaled back with every moving channel alike (rest is intact).
LIMIT_ROUNDS = 3
#: The fraction's search: the largest intact of 1 - 2^-k (k from this down to 1), then bisection up to the next
#: grid point. Each test is a face (deformed along the round's segment, :meth:`MuscleField.along`) checked around
#: the faults (:meth:`MeshChecker.near`), and the face settled on is checked whole; a finer search (k from 6, 4
#: bisections) fitted the markers no better (docs/preview.md).
LIMIT_GRID = 4
LIMIT_BISECTIONS = 3
#: A channel whose reach over the faulty vertices is below this share of the farthest-reaching channel's is left
#: as solved in that round.
INFLUENCE_SHARE = 0.05
#: A channel given back after the rounds (``IntactLimiter``'s ``restorable``, the jaw) is given back when the rounds
#: kept less than this share of its way from rest and took more than this share of its range.
RESTORE_BELOW = 0.25


class IntactLimiter:
    """Scales solved contractions back to where the rig's face is intact (see the module's docstring).

    Args:
        checker: the rig's skin checker (its rest mesh, triangles, edges and eyeballs).
        deform: contractions (C,) -> vertices (V, 3) as the pictures draw them before the hold (the rig's
            deformation, then the lid guard).
        rest: (C,) the contractions of the rest face (which is intact).
        influence: (C, V) how far each channel can move each vertex over its range (any consistent unit).
        along: optional, ``along(q, step)`` -> ``at(c, g)`` or None: the faces ``deform`` gives at ``c = q - g step``
            (g in [0, 1]) made cheaply for one round's search, where they are the same to rounding
            (:meth:`~streamer.core.muscles.MuscleField.along`); None where it cannot (each face is then deformed
            in full).
        near_first: each round's search checks only the elements around the faults it cuts for, then the face
            it settles on whole (see :meth:`limit`); False: the whole face at every fraction tried.
    """

    def __init__(self, checker: MeshChecker, deform: Callable[[np.ndarray], np.ndarray], rest, influence,
                 along: Callable | None = None, near_first: bool = True, restorable=(), ranges=None):
        self.checker = checker
        self.deform = deform
        self.along = along
        self.near_first = bool(near_first)
        #: Channels given back after the rounds where these cut them nearly to rest (:meth:`_given_back`), and the
        #: (C, 2) ranges that "nearly" is measured against.
        self.restorable = tuple(int(c) for c in restorable)
        self.ranges = None if ranges is None else np.asarray(ranges, dtype=np.float64)
        if self.restorable and self.ranges is None:
            raise ValueError("restorable channels need the ranges")
        #: Times a restorable channel was given back some of its way (one a frame with the jaw alone).
        self.given_back = 0
        self.rest = np.asarray(rest, dtype=np.float64)
        #: (C, V) how far each channel can move each vertex over its range.
        self.influence = np.asarray(influence, dtype=np.float64)
        #: Frames (calls of :meth:`limit`) whose contractions were scaled back, and faces checked (each deformed
        #: in full, or along a round's segment: ``deformed_along`` of them).
        self.limited = 0
        self.deformations = 0
        self.deformed_along = 0
        #: Faces of which only the elements around a round's faults were checked.
        self.checked_near = 0

    def faulty_vertices(self, contractions) -> np.ndarray:
        """(V,) bool: the vertices of the elements that are faulty by the hold's bounds at ``contractions``."""
        self.deformations += 1
        return self.checker.faulty_vertices(self.deform(np.asarray(contractions, dtype=np.float64)))

    def shares(self, faulty: np.ndarray, way: np.ndarray) -> np.ndarray:
        """(C,) in [0, 1]: how far each moving channel (``way`` from rest not 0) can move the ``faulty`` vertices
        over its range (its largest displacement over them), against the one that can move them most; below
        ``INFLUENCE_SHARE``, 0.

        By the range, not by the present contraction: weighed by the contraction, the shares change with every
        frame's contractions and a channel drifts over the threshold and back, and the cut jumped with it (the
        largest frame-to-frame step on Cheeks at Θ 1 twice as large; docs/preview.md)."""
        reach = np.where(way != 0.0, self.influence[:, faulty].max(axis=1, initial=0.0), 0.0)
        top = reach.max(initial=0.0)
        if top <= 0.0:
            return (way != 0.0).astype(np.float64)
        share = reach / top
        return np.where(share > INFLUENCE_SHARE, share, 0.0)

    def limit(self, contractions) -> np.ndarray:
        """``contractions`` (C,), or a copy scaled back toward rest where they would tear the face.

        Per round, each channel's way from rest is cut in proportion to how far it can move the faulty vertices
        (:meth:`shares`): by ``(1 - f)`` times its share, ``f`` the fraction nearest to 1 that leaves the face
        intact; so the channel that reaches the torn part most gives up the most, one that barely reaches it
        little, and one that does not reach it nothing. With ``near_first`` (the default) a round's search checks
        only the elements around the faults it cuts for, and the face at the fraction found is checked whole: a
        fault found elsewhere there is the next round's. After ``LIMIT_ROUNDS`` rounds, every moving channel is
        cut alike, its search checking the whole face (at ``f = 0`` the face is at rest, which is intact)."""
        q = np.asarray(contractions, dtype=np.float64)
        bad = self.faulty_vertices(q)
        if not bad.any():
            return q
        self.limited += 1
        solved = q
        for round_ in range(LIMIT_ROUNDS + 1):
            way = q - self.rest
            last = round_ == LIMIT_ROUNDS
            share = (way != 0.0).astype(np.float64) if last else self.shares(bad, way)
            q, bad = self._scaled_back(q, share, None if last or not self.near_first else bad)
            if not bad.any():
                return self._given_back(solved, q) if self.restorable else q
        return self.rest.copy()      # not reached: the last round's search ends at an intact fraction or at rest

    def _given_back(self, solved: np.ndarray, q: np.ndarray) -> np.ndarray:
        """``q`` (intact) with each restorable channel the rounds cut nearly to rest given back as much of its way
        toward ``solved`` as leaves the face intact (the whole face checked at each fraction tried; the search
        as a round's: from the top, then bisection).

        The shares go by reach, and a channel that turns the whole lower face about a hinge (the jaw) reaches every
        fault there farther than any muscle does, whether or not its motion is what tears: the rounds then take it
        to rest, and back to where it was solved on the next frame the face is whole (on JawMoCap at Θ 2 the jaw
        fell from 0.52 to rest in one frame, four times; docs/preview.md). Given back, it closes only as far as
        the face needs."""
        out = q
        span = self.ranges[:, 1] - self.ranges[:, 0]
        for c in self.restorable:
            way = solved[c] - self.rest[c]
            if way == 0.0:
                continue
            kept = (out[c] - self.rest[c]) / way
            if kept >= RESTORE_BELOW or (1.0 - kept) * abs(way) <= RESTORE_BELOW * span[c]:
                continue

            def at(g: float, c=c, kept=kept, way=way) -> np.ndarray:
                trial = out.copy()
                trial[c] = self.rest[c] + (kept + g * (1.0 - kept)) * way
                return trial

            if not self.faulty_vertices(at(1.0)).any():
                out = at(1.0)          # all of its way: it tore nothing
                self.given_back += 1
                continue
            low, _ = _nearest_intact(lambda g: self.faulty_vertices(at(g)))   # g = 0, the rounds' result, is intact
            if low > 0.0:
                out = at(low)
                self.given_back += 1
        return out

    def _scaled_back(self, q: np.ndarray, share: np.ndarray, near: np.ndarray | None = None):
        """``(q', faulty)``: ``q`` with each channel's way from rest cut by ``(1 - f) share``, ``f`` the intact
        fraction nearest to 1 the search finds (``LIMIT_*``; from the top, because a fault need not be monotone
        along the way), and the whole face's faulty vertices at ``q'`` (none if ``f`` was found and nothing else
        is torn there). With ``near`` (V,) bool, the search checks only the elements touching those vertices."""
        way = q - self.rest
        step = share * way
        # The faces of this round's search lie on one segment of contractions, q - (1 - f) step: made from two
        # sums over the fields instead of one per face where that is exact to rounding (``along``).
        along = self.along(q, step) if self.along is not None else None
        part = self.checker if near is None else self.checker.near(near)

        def at(f: float) -> np.ndarray:
            return self.rest + (1.0 - (1.0 - f) * share) * way

        def face_at(f: float) -> np.ndarray:
            self.deformations += 1
            if along is None:
                return self.deform(at(f))
            self.deformed_along += 1
            return along(at(f), 1.0 - f)

        def faulty_at(f: float) -> np.ndarray:
            if near is not None:
                self.checked_near += 1
            return part.faulty_vertices(face_at(f))

        low, bad_low = _nearest_intact(faulty_at)
        if bad_low is None or near is not None:
            # The whole face at the fraction found (with ``near``, what the search did not look at).
            bad_low = self.checker.faulty_vertices(face_at(low))
        return at(low), bad_low


def _nearest_intact(faulty_at: Callable[[float], np.ndarray]) -> tuple[float, np.ndarray | None]:
    """``(f, faulty)``: the fraction of a way nearest to 1 found intact, with ``faulty_at(f)``'s (empty) answer
    there (None if it is 0, which the caller knows to be intact and which is not tested): the largest intact of
    1 - 2^-k (k = ``LIMIT_GRID`` down to 1), searched from the top because a fault need not be monotone along the
    way, then ``LIMIT_BISECTIONS`` bisections up to the next grid point (between 0 and 1/2 if none is intact)."""
    low, high, bad_low = 0.0, 0.5, None
    for k in range(LIMIT_GRID, 0, -1):
        f = 1.0 - 2.0 ** -k
        bad = faulty_at(f)
        if not bad.any():
            low, high, bad_low = f, (1.0 if k == LIMIT_GRID else 1.0 - 2.0 ** -(k + 1)), bad
            break
    for _ in range(LIMIT_BISECTIONS):
        mid = 0.5 * (low + high)
        bad = faulty_at(mid)
        if bad.any():
            high = mid
        else:
            low, bad_low = mid, bad
    return low, bad_low


class IntactSolver:
    """A contraction solver whose every result describes an intact face.

    Each frame is solved as usual; where the result would tear the face, the :class:`IntactLimiter` cuts the
    channels back. With ``resolve_rounds`` > 0 the frame is then solved again with each cut channel's box
    narrowed to between rest and where it was cut (the others free to make up for it on the markers), and limited
    again, that many times at most. That fits the markers better where it cuts, but makes the contractions jump:
    a free channel can swing across its range between two frames to make up for a cut (measured in
    docs/preview.md), which an engine shows as a pop; so the default is
    0, the cut alone, whose frame-to-frame steps stay near the solve's own. The solver's own warm start stays its
    unlimited solution (the next frame is solved from where the markers put it). Everything but :meth:`solve`
    and :meth:`solve_take` is the solver's."""

    def __init__(self, solver, limiter: IntactLimiter, resolve_rounds: int = 0):
        self.solver = solver
        self.limiter = limiter
        self.resolve_rounds = int(resolve_rounds)
        #: Frames whose contractions were cut back.
        self.limited = 0

    def __getattr__(self, name):
        # Only what this object lacks reaches here; "solver" itself (not yet set while a copy or an unpickling
        # builds the object) and the special names must not recurse into it.
        if name == "solver" or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.solver, name)

    def solve(self, markers, start=None) -> np.ndarray:
        solved = self.solver.solve(markers, start)
        out = self.limiter.limit(solved)
        if out is solved:
            return solved
        self.limited += 1
        if not self.resolve_rounds:
            return out
        rest = self.limiter.rest
        low, high = self.solver.ranges[:, 0].copy(), self.solver.ranges[:, 1].copy()
        for _ in range(self.resolve_rounds):
            cut = out != solved
            above = cut & (solved > rest)
            below = cut & (solved < rest)
            # A cut channel stays between rest and its cut: the re-solve may not carry it past rest to the
            # other end of its range (a lip pushed out, cut, then pulled in: a jump across the range).
            high[above] = np.minimum(high[above], out[above])
            low[above] = np.maximum(low[above], np.minimum(rest[above], out[above]))
            low[below] = np.maximum(low[below], out[below])
            high[below] = np.minimum(high[below], np.maximum(rest[below], out[below]))
            solved = self.solver.solve_within(markers, low, high, start=out)
            out = self.limiter.limit(solved)
            if out is solved:
                break
        return out

    # The solver's own loop over the frames, calling this object's solve (delegated, it would call the solver's).
    solve_take = ContractionSolver.solve_take
