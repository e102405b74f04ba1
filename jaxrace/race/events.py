"""Race events between cars: the rules every counter of them applies.

The race command counts events step by step inside its jitted rollout
(:mod:`jaxrace.eval.race_metrics`); a dataset counts them from its stored
records, all steps at once (:mod:`jaxrace.data.interactions`). Both apply the
rules here, so an overtake, a contact or a car alongside means the same in a
race summary and in ``jaxrace inspect``. Each rule takes JAX arrays (traced
or not) or NumPy arrays and computes with the library of its inputs (NumPy
stays NumPy, so counting a dataset compiles nothing), with any leading batch
axes before the last, car axis C:

* overtake: two active cars swap order by progress ``s`` (which counts laps,
  so lapping a car is no swap), credited to the car that moved ahead;
* tactic entry: a car's tactic differs from its tactic of the step before;
* contact onset: a car touches a partner other than its last one, or its
  last one again after more than ``repeat_steps`` steps without any contact
  (cars rubbing or stuck together make one contact); it was caused by the
  car behind (its partner ahead in progress), or, when the two are alongside
  (a progress gap under half a car length), by the car that moved toward the
  other faster;
* alongside: another active car overlaps it along the track (a progress gap
  under the mean of the two car lengths; progress counts laps, so a car a
  lap ahead or behind is never alongside);
* near: another active car within a radius, straight-line distance.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxrace.track.frenet import wrap_progress

CONTACT_REPEAT_S = 1.0  # s: touches of the same two cars at most this far apart are one contact


def order_swaps(s_old, s_new, active):
    """(..., C, C) bool: car i (row) moved from behind car j to ahead of it, both active.

    Args:
      s_old, s_new: (..., C) progress before and after, m.
      active: (..., C) bool, the cars that count (those active after).
    """
    both = active[..., :, None] & active[..., None, :]
    return both & (s_old[..., :, None] < s_old[..., None, :]) & (s_new[..., :, None] > s_new[..., None, :])


def tactic_entries(tactic, prev_tactic, active):
    """(..., C) bool: an active car took up a tactic (>= 0) other than its previous one."""
    return (tactic != prev_tactic) & (tactic >= 0) & active


def contact_onset(partner, last_partner, quiet_steps, repeat_steps: int):
    """(..., C) bool: a contact starts.

    Args:
      partner: (..., C) int, the car in contact now, -1 for none.
      last_partner: (..., C) int, the partner of the car's last contact (-1: none yet).
      quiet_steps: (..., C) int, steps since that contact, not counting this
        one (any number above ``repeat_steps`` when there was none).
      repeat_steps: contacts with the same partner at most this many steps
        apart are one contact.
    """
    return (partner >= 0) & ((partner != last_partner) | (quiet_steps > repeat_steps))


def contact_caused(onset, gap, ey, ey_partner, lateral_speed, lateral_speed_partner, car_length):
    """(..., C) bool: the car caused the contact that starts now.

    Args:
      onset: (..., C) bool, :func:`contact_onset`.
      gap: (..., C) progress of the partner minus the car's own, wrapped to
        the nearest lap, m (> 0: the partner is ahead).
      ey, ey_partner: (..., C) lateral offsets of the car and of its partner, m.
      lateral_speed, lateral_speed_partner: (..., C) speeds across the track,
        m/s, left positive.
      car_length: the car's length, m (scalar or (..., C)).
    """
    alongside = _xp(gap).abs(gap) < 0.5 * car_length
    toward_partner = lateral_speed * _sign(ey_partner - ey)
    toward_me = lateral_speed_partner * _sign(ey - ey_partner)
    return onset & _xp(gap).where(alongside, toward_partner > toward_me, gap > 0)


def alongside(s, active, car_length):
    """(..., C) bool: an active car with another active car overlapping it along the track.

    Args:
      s: (..., C) progress, m (counting laps).
      active: (..., C) bool.
      car_length: scalar or (..., C) car lengths, m.
    """
    xp = _xp(s)
    length = xp.asarray(car_length)
    if length.ndim:
        length = 0.5 * (length[..., :, None] + length[..., None, :])
    return (_others(active) & (xp.abs(s[..., None, :] - s[..., :, None]) < length)).any(axis=-1)


def within(x, y, active, radius_m: float):
    """(..., C, C) bool: cars i and j are both active, i != j, and at most ``radius_m`` apart.

    Straight-line distance in the inputs' precision, from world positions ``x``, ``y`` (..., C), m.
    """
    d2 = (x[..., None, :] - x[..., :, None]) ** 2 + (y[..., None, :] - y[..., :, None]) ** 2
    return (d2 <= radius_m * radius_m) & _others(active)


def near(x, y, active, radius_m: float):
    """(..., C) bool: an active car with another active car within ``radius_m`` (:func:`within`)."""
    return within(x, y, active, radius_m).any(axis=-1)


def at_partner(x, partner):
    """(..., C) values of ``x`` at each car's partner (``partner`` -1: at car 0; mask with the onset)."""
    xp = _xp(partner)
    return xp.take_along_axis(x, xp.clip(partner, 0, partner.shape[-1] - 1), axis=-1)


def wrap_gap(raw, track_length):
    """:func:`~jaxrace.track.frenet.wrap_progress` of a progress difference (``track_length`` None: as it is)."""
    return raw if track_length is None else wrap_progress(raw, track_length)


def _xp(x):
    """The array library of ``x``: NumPy for NumPy arrays and scalars, else jax.numpy."""
    return np if isinstance(x, (np.ndarray, np.generic)) else jnp


def _others(active):
    """(..., C, C) bool: i and j both active and i != j."""
    xp = _xp(active)
    return active[..., :, None] & (active[..., None, :] & ~xp.eye(active.shape[-1], dtype=bool))


def _sign(x):
    return _xp(x).sign(x)
