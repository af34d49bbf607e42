"""Id-less association where landmarks stand closer than the pose's uncertainty (issue 16, UTIAS dataset3): a
reading that a fresh tentative entry explains better than the mapped landmark JCBB gave it goes to the
tentative list (association.prefer_tentative), an entry seen in turn with a landmark never takes its readings,
and a landmark with an id'd reading in a message is no candidate for the id-less readings beside it."""

from __future__ import annotations

import numpy as np

from lie_estimation.filter.association import NO_ID
from lie_estimation.filter.mapping import MappingFilter
from lie_estimation.lie.se2 import SE2
from lie_estimation.sensors.landmarks import LandmarkMap

EMPTY = LandmarkMap({}, dim=2)
A = np.array([2.0, 0.0])


def _mapped(sigma: float = 0.01, sightings: int = 3) -> MappingFilter:
    """A filter at the identity that has mapped landmark 7 at A from readings with its id."""
    f = MappingFilter(SE2.identity(), np.eye(3) * 1e-6, dim=2)
    for _ in range(sightings):
        f.correct_landmarks([7], A[None], sigma, EMPTY)
    return f


def _idless(f: MappingFilter, *points: np.ndarray, sigma: float = 0.01) -> list:
    return f.correct_landmarks(np.full(len(points), NO_ID, dtype=np.uint32), np.array(points), sigma, EMPTY)


def _turn(f: MappingFilter, sigma_heading: float) -> None:
    """Standing still while the heading's uncertainty grows (a turn on noisy odometry)."""
    f.predict(np.zeros(3), np.diag([0.0, 0.0, sigma_heading ** 2]))


def test_a_new_landmark_beside_a_mapped_one_is_not_taken_for_it_when_the_heading_is_uncertain():
    f = _mapped()
    B = np.array([2.0, 0.8])  # the robot has not moved: B is where it is seen; landmark 7 is out of view
    _turn(f, 0.1)  # 0.2 m across at 2 m: B, 0.8 m beside 7, is outside 7's gate (d² ≈ 16)
    (c,) = _idless(f, B)
    assert c.reason == "tentative"
    _turn(f, 0.066)  # now 0.24 m across: B is inside 7's gate (d² ≈ 11) and JCBB pairs it with 7 ...
    (c,) = _idless(f, B)
    # ... but the entry B started explains the reading better: it waits in the tentative list, the heading is
    # not turned by ~0.35 rad to make B fit landmark 7 (−2 ln of the likelihood ratio ≈ 11: the test at 1 %
    # that an entry seen once must pass)
    assert c.reason == "tentative" and c.id == NO_ID
    assert abs(f.X.angle) < 1e-3 and np.allclose(f.landmarks[0], A, atol=1e-3)
    (c,) = _idless(f, B)  # the third sighting: B is a landmark of its own
    assert c.reason == "added" and len(f.landmark_ids) == 2
    assert np.linalg.norm(f.landmarks[1] - B) < 1e-3 and abs(f.X.angle) < 1e-3


def test_an_entry_seen_in_turn_with_a_landmark_does_not_take_its_readings():
    f = _mapped(sigma=0.03)
    (c,) = _idless(f, A + [0.0, 0.2], sigma=0.03)  # a stray point next to 7 (outside its gate): an entry
    assert c.reason == "tentative"
    (c,) = _idless(f, A, sigma=0.03)  # 7 seen after the entry began
    assert c.reason == "accepted" and c.id == 7
    # between the two, nearer the entry: the entry would explain it better, but a landmark and an entry seen in
    # turn at one place are one object, and the reading is 7's
    (c,) = _idless(f, A + [0.0, 0.11], sigma=0.03)
    assert c.reason == "accepted" and c.id == 7


def test_a_landmark_with_an_id_in_the_message_is_no_candidate_for_the_id_less_readings():
    f = _mapped()
    out = f.correct_landmarks(np.array([7, NO_ID], dtype=np.uint32), np.array([A, A + [0.0, 0.02]]), 0.01, EMPTY)
    assert out[0].reason == "accepted" and out[0].id == 7
    assert out[1].reason == "tentative" and out[1].id == NO_ID  # not a second reading of 7 in one message
