"""How the training pairs are formed: their frame gaps and the label-free augmentation.

:class:`~unpwc_svdlo.train.config.TrainConfig` holds these settings (flat in its JSON) and
builds an :class:`Augmentation` from them; :class:`~unpwc_svdlo.train.pairs.FramePairs`
draws each pair's augmentation from it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["Augmentation", "check_frame_gaps"]

# The range of each field of Augmentation, in field order.
LIMITS = {"reverse_prob": (0.0, 1.0), "yaw_max_deg": (0.0, 180.0), "scale_max": (1.0, 2.0),
          "turn_max_deg": (0.0, 10.0), "tilt_max_deg": (0.0, 10.0)}


@dataclass(frozen=True)
class Augmentation:
    """The label-free augmentation of a training pair; the defaults turn every part off.

    ``reverse_prob``: the probability that a pair is given backwards (source frame k+g,
    target k). ``yaw_max_deg``: both clouds turned by one yaw drawn from +-yaw_max_deg
    degrees about the sensor's z axis. ``scale_max``: both clouds' points scaled by one
    factor drawn log-uniformly from [1/scale_max, scale_max]. ``turn_max_deg`` and
    ``tilt_max_deg``: a change of yaw (about z) and of pitch (about y) drawn from +-that many
    degrees, split between the pair's clouds as on an arc. :class:`FramePairs
    <unpwc_svdlo.train.pairs.FramePairs>` says exactly how each is applied.
    """

    reverse_prob: float = 0.0
    yaw_max_deg: float = 0.0
    scale_max: float = 1.0
    turn_max_deg: float = 0.0
    tilt_max_deg: float = 0.0

    def checked(self, what: str) -> "Augmentation":
        """This augmentation with every field a float; ``ValueError`` naming ``what``
        unless 0 <= reverse_prob <= 1, 0 <= yaw_max_deg <= 180, 1 <= scale_max <= 2,
        0 <= turn_max_deg <= 10 and 0 <= tilt_max_deg <= 10."""
        for name, (lo, hi) in LIMITS.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                raise ValueError(f"{what}: {name} must be a number in [{lo:g}, {hi:g}], "
                                 f"got {v!r}")
        return dataclasses.replace(self, **{n: float(getattr(self, n)) for n in LIMITS})

    @property
    def active(self) -> bool:
        """Whether any part is on."""
        return (self.reverse_prob > 0 or self.yaw_max_deg > 0 or self.scale_max > 1
                or self.turn_max_deg > 0 or self.tilt_max_deg > 0)


def check_frame_gaps(gaps, what: str) -> tuple[int, ...]:
    """``gaps`` as a tuple of distinct integers >= 1, or ``ValueError`` naming ``what``."""
    ok = not isinstance(gaps, (int, str)) and all(
        isinstance(g, int) and not isinstance(g, bool) and g >= 1 for g in gaps)
    if not ok or not gaps or len(set(gaps)) != len(gaps):
        shown = list(gaps) if ok else gaps
        raise ValueError(f"{what} must be distinct integers >= 1, got {shown!r}")
    return tuple(gaps)
