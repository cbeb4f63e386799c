"""Stick, slip and stepping of the contact: the hybrid of the chapter's two models.

The chapter identifies two models, each for its own regime: the sub-step model
(1.5)-(1.10) while the contact sticks, and the step law (1.13)-(1.20) for stepping. The
sub-step model alone cannot make steps: its dominant pole (-5,132 rad/s, 817 Hz) filters
a fast edge, so a fast fall only brings x_sub back to 0. The board therefore combines
them, deciding from the voltage waveform alone (never from a controller's mode):

* Body position x = w + x_sub. ``x_sub`` always follows the sub-step model driven by the
  amplifier output (it is the deformation of actuator and asperity); ``w`` is the
  accumulated slip (plastic) displacement of the contact.
* Stick criterion: the slope of the voltage. A piece whose |dU/dt| is at or below the
  stick limit never slips (w stays constant). Pieces steeper than the stick limit with the
  same sign form one fast *edge*; each edge is one slip event.
* An edge is a physical event, not a list of pieces: it goes on across a hold or a slow
  piece (one that alone would stick) as long as the contact has not relaxed, i.e. for
  less than the relaxation time ``contact_relax_s`` (5 us) since the edge's last fast
  piece, and as long as the edge's mean slope from its start (holds included) stays above
  the stick limit. So a fast fall cut into short pieces (5 x 30 V with 10 ns holds) slips
  like the same fall unbroken, while a staircase of small fast steps whose mean slope
  sticks (a slow ramp written step by step) never merges into a slip, and successive
  sawtooth periods (a rise of ~94 us at 10 kHz between falls) stay separate edges. The
  voltage covered by the bridged slow pieces counts in the edge's swing (the edge is the
  whole fall), and once an edge has bridged a hold its break-away fraction is driven by
  the lesser of its steepest slope and its mean slope (a chopped edge is no faster than
  it averages); slip is plastic, so a bridged edge never runs w back. An edge that never
  bridges a hold is computed exactly as before (the bit-identical fast path).
* Step law: an edge of swing dU slips the contact by

      dw = -sgn(dU) * beta(s_max) * alpha * max(|dU| - U0, 0) * (1 + eps(w_edge))

  applied progressively as the edge is integrated (the dead zone makes it monotonic in
  the swing covered so far). ``beta`` is the elastoplastic break-away fraction of the
  chapter's (1.3) / Fig. 1.6, driven by the edge's steepest slope: 0 at the stick limit,
  1 from the gross-slip slope on, the half-sine blend of Dupont et al. in between.
  ``eps`` is the friction map (below).

Why this reproduces (1.18). Over one sawtooth period in steady state x_sub is periodic
(it ends where it started), so the net step per period is exactly the slip of the fast
edge: alpha (|U| - U0) in the direction of the slow edge, for any frequency at which the
slow edge sticks, and nothing for |U| <= U0 (the dead zone: the body only moves back and
forth in the stick mode).

Reconciling (1.13)-(1.20) with the sub-step model. (1.13) writes a step as
x_step = x_sub^U - Delta_back with x_sub^U = G(0) U the static sub-step deflection. With
the state-space model G(0) = 0.947 nm/V (the chapter's rounded (1.10) gives 0.933 nm/V;
we use the unrounded state-space value everywhere), and in this model the body moves
by dw + (change of x_sub) over a fast fall from U to 0 after a slow rise, i.e.
Delta_back = G(0) U - alpha (U - U0) = K_back U with
K_back = G(0) - alpha (1 - U0/U): exactly (1.20). Because alpha = 1.565 nm/V exceeds
G(0), K_back < 0 for U > alpha U0 / (alpha - G(0)) = 88.6 V: the body overshoots forward
during a large slip. The model carries this by construction, not as a fitted number.
The step at 150 V is alpha (150 - 35) = 180 nm; the chapter's "about 200 nm" reading of
Fig. 1.13 and (1.18) differ by ~10 %, and we follow (1.18), the identified law.

Saturation above ~10 kHz (Fig. 1.14b). With the default rise fraction (1.0: the fall
runs at the amplifier slew, 6 us for 150 V, and the rest of the period rises) the rising
slope at 150 V is 150 V / (1/f - 6 us): 1.6e6 V/s at 10 kHz, just below the stick limit
(1.7e6 V/s). Faster, the rise itself enters break-away and slips backwards by
beta * alpha (|U| - U0), and the slew-limited fall takes a growing share of the period.
The speed therefore stops following (1.18) at ~10 kHz, saturates near 2 mm/s around
11-13 kHz and falls to 0 by ~20 kHz, with the friction map's fluctuation on top. At lower
amplitudes the rise is gentler and (1.18) holds to higher frequencies.

Known disagreement: Fig. 1.8 reports that a 150 V, 2250 Hz sine drifts (peak slope
2.1e6 V/s) while a 75 V, 5 kHz sine does not (peak slope 2.4e6 V/s). No slope threshold
can honour both; we keep the slope criterion the SPEC calls for, with which both sines
enter break-away (a slow drift, beta < 0.25).

Friction map: friction varies along the travel (the chapter: steps "not very
predictable"). eps(w) interpolates linearly between seeded uniform values in
[-v, +v] placed every ``friction_cell_m`` along the contact position, v = 10 % by default.
It is zero-mean, so the mean step over many periods still follows (1.18), while
open-loop step counting drifts. The values come from a counter-based hash of
(seed, cell), so the map is defined over any travel with no stored table.
"""

from __future__ import annotations

import math

from virtual_board.config import BoardConfig

__all__ = ["Contact", "break_away_fraction", "FrictionMap"]

_MASK64 = (1 << 64) - 1
#: friction-map nodes kept hashed (at the default 200 nm cells: 2 mm of travel; then start afresh)
_NODE_CACHE = 10_000


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


class FrictionMap:
    """Seeded, position-dependent relative step variation eps(x), |eps| <= variation."""

    def __init__(self, seed: int, variation: float, cell_m: float) -> None:
        self._key = _splitmix64(seed & _MASK64)
        self._variation = variation
        self._cell = cell_m
        # node values already hashed: every slip edge reads the map (once per sawtooth
        # period), a step (~180 nm) is about one cell, so consecutive edges share nodes,
        # and the 64-bit hash in Python integers costs ~0.6 us a node (a lookup ~0.06 us)
        self._nodes: dict[int, float] = {}

    def _node(self, k: int) -> float:
        # _splitmix64(key ^ k), written out: a new node is hashed about every other tick
        x = ((self._key ^ (k & _MASK64)) + 0x9E3779B97F4A7C15) & _MASK64
        x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
        h = x ^ (x >> 31)
        return self._variation * ((h >> 11) * (2.0 / (1 << 53)) - 1.0)

    def _cached(self, k: int) -> float:
        v = self._nodes.get(k)
        if v is None:
            if len(self._nodes) >= _NODE_CACHE:
                self._nodes.clear()
            v = self._nodes[k] = self._node(k)
        return v

    def __call__(self, x_m: float) -> float:
        """eps at contact position ``x_m`` (m): relative step variation, dimensionless."""
        if self._variation == 0.0:
            return 0.0
        u = x_m / self._cell
        k = math.floor(u)
        frac = u - k
        nodes = self._nodes  # self._cached(k) and (k + 1), their hits written out
        v0 = nodes.get(k)
        if v0 is None:
            v0 = self._cached(k)
        v1 = nodes.get(k + 1)
        if v1 is None:
            v1 = self._cached(k + 1)
        return (1.0 - frac) * v0 + frac * v1


def break_away_fraction(slope: float, stick: float, gross: float) -> float:
    """Elastoplastic break-away fraction beta(|dU/dt|): 0 up to ``stick``, 1 from ``gross``."""
    s = abs(slope)
    if s <= stick:
        return 0.0
    if s >= gross:
        return 1.0
    return 0.5 * math.sin(math.pi * (s - 0.5 * (stick + gross)) / (gross - stick)) + 0.5


class Contact:
    """Accumulated slip ``w`` (m) and the slip-event count, fed one linear voltage piece at a time."""

    def __init__(self, config: BoardConfig, seed: int) -> None:
        self._cfg = config
        self._map = FrictionMap(seed, config.friction_variation, config.friction_cell_m)
        self.w: float = 0.0
        self.slip_events: int = 0
        # sign of the fast edge in progress (0: none). VirtualBoard.advance_to inlines the
        # stick branch of on_piece for the usual case (no edge open: nothing to do), which
        # is every piece but the fast edges and the few after them, so a change to that
        # branch must be mirrored there.
        self._edge_sign = 0
        self._swing = 0.0  # V covered by the edge: its fast pieces and bridged slow ones
        self._max_slope = 0.0
        self._applied = 0.0
        self._factor = 1.0
        self._elapsed = 0.0  # s from the edge's start to the end of its last fast piece
        self._quiet = 0.0  # s of slow pieces since the edge's last fast piece
        self._bridge = 0.0  # V those slow pieces covered, signed in the edge's direction
        self._bridged = False  # the edge went on across a hold (mean-slope cap, no run-back)

    def friction_factor(self, x_m: float) -> float:
        """1 + eps(x): the friction map's step multiplier at contact position ``x_m``."""
        return 1.0 + self._map(x_m)

    def on_piece(self, h: float, rate: float) -> None:
        """Account for a voltage piece of duration ``h`` (s) and slope ``rate`` (V/s)."""
        if h <= 0.0:
            return
        cfg = self._cfg
        stick = cfg.stick_limit_v_per_s
        slope = abs(rate)
        if slope <= stick:
            if self._edge_sign:
                self._hold(h, rate)
            return
        sign = 1 if rate > 0.0 else -1
        if sign != self._edge_sign:
            self._edge_sign = sign
            self._swing = 0.0
            self._max_slope = 0.0
            self._applied = 0.0
            self._factor = 1.0 + self._map(self.w)  # friction_factor(w)
            self._elapsed = self._quiet = self._bridge = 0.0
            self._bridged = False
            self.slip_events += 1
        elif self._quiet:  # the same edge after a hold shorter than the relaxation time
            self._swing += self._bridge
            self._elapsed += self._quiet
            self._quiet = self._bridge = 0.0
            self._bridged = True
        # a fast edge: once per sawtooth period on the per-tick path, hence no max() and
        # no call for the usual full break-away (beta = 1 from the gross-slip slope on)
        swing = self._swing = self._swing + slope * h
        self._elapsed += h
        if slope > self._max_slope:
            self._max_slope = slope
        gross = cfg.gross_slip_v_per_s
        s = self._max_slope
        if self._bridged and swing < s * self._elapsed:
            s = swing / self._elapsed  # a chopped edge breaks away as fast as it averages
        beta = 1.0 if s >= gross else break_away_fraction(s, stick, gross)
        dead = swing - cfg.u0_v
        target = -sign * beta * cfg.alpha_m_per_v * (dead if dead > 0.0 else 0.0) * self._factor
        if self._bridged and abs(target) <= abs(self._applied):
            return  # slip is plastic: a lower mean slope does not run the contact back
        self.w += target - self._applied
        self._applied = target

    def _hold(self, h: float, rate: float) -> None:
        """A slow piece (``h`` s at ``rate`` V/s, |rate| <= stick limit) while an edge is open:
        the edge ends once the contact has relaxed (``contact_relax_s`` of slow pieces
        since its last fast piece) or once its mean slope from its start, this piece
        included, has dropped to the stick limit (then the waveform is a slow one
        written in steps). Otherwise the piece is bridged if a fast piece of the same
        sign follows. Once met, either condition stays met under further slow pieces
        (quiet time only grows; a slow piece adds at most stick x h to the swing and
        exactly stick x h to the right-hand side), so where the board's time grid cuts a
        slow piece changes nothing."""
        cfg = self._cfg
        quiet = self._quiet + h
        bridge = self._bridge + self._edge_sign * rate * h
        if quiet > cfg.contact_relax_s or self._swing + bridge <= cfg.stick_limit_v_per_s * (self._elapsed + quiet):
            self._edge_sign = 0  # relaxed: any edge in progress has ended
            return
        self._quiet = quiet
        self._bridge = bridge
