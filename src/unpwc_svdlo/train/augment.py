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
          "turn_max_deg": (0.0, 10.0), "tilt_max_deg": (0.0, 10.0),
          "dropout_max": (0.0, 0.9), "drop_lowest_extra_max": (0.0, 0.5),
          "range_noise_m": (0.0, 0.2), "height_max_m": (0.0, 1.0)}


@dataclass(frozen=True)
class Augmentation:
    """The label-free augmentation of a training pair; the defaults turn every part off.

    ``reverse_prob``: the probability that a pair is given backwards (source frame k+g,
    target k). ``yaw_max_deg``: both clouds turned by one yaw drawn from +-yaw_max_deg
    degrees about the sensor's z axis. ``scale_max``: both clouds' points scaled by one
    factor drawn log-uniformly from [1/scale_max, scale_max]. ``turn_max_deg`` and
    ``tilt_max_deg``: a change of yaw (about z) and of pitch (about y) drawn from +-that many
    degrees, split between the pair's clouds as on an arc.

    The sensor-side parts change only the network's input clouds (the loss keeps the clean
    clouds, so the network learns to see through them): ``dropout_max``, each network
    cloud loses a fraction drawn uniformly from [0, dropout_max] of its points, the rest
    repeated to the network's size as the preprocessing does for a sparse scan (a sparser
    sensor); ``drop_lowest_extra_max``, both network clouds lose their lowest fraction
    drawn from [0, drop_lowest_extra_max] of points (one fraction a pair: a larger U-drop
    than the preprocessing's); ``range_noise_m``, every network point moves along its ray
    by Gaussian noise whose standard deviation is ``range_noise_m`` at 20 m and grows in
    proportion to the range. ``height_max_m``: every cloud of the pair (network and loss)
    raised by one offset drawn from +-height_max_m metres (another mounting height).
    :class:`FramePairs <unpwc_svdlo.train.pairs.FramePairs>` says exactly how each is
    applied.
    """

    reverse_prob: float = 0.0
    yaw_max_deg: float = 0.0
    scale_max: float = 1.0
    turn_max_deg: float = 0.0
    tilt_max_deg: float = 0.0
    dropout_max: float = 0.0
    drop_lowest_extra_max: float = 0.0
    range_noise_m: float = 0.0
    height_max_m: float = 0.0

    def checked(self, what: str) -> "Augmentation":
        """This augmentation with every field a float; ``ValueError`` naming ``what``
        unless each field lies in its range: 0 <= reverse_prob <= 1, 0 <= yaw_max_deg <= 180,
        1 <= scale_max <= 2, 0 <= turn_max_deg <= 10, 0 <= tilt_max_deg <= 10,
        0 <= dropout_max <= 0.9, 0 <= drop_lowest_extra_max <= 0.5,
        0 <= range_noise_m <= 0.2 and 0 <= height_max_m <= 1."""
        for name, (lo, hi) in LIMITS.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                raise ValueError(f"{what}: {name} must be a number in [{lo:g}, {hi:g}], "
                                 f"got {v!r}")
        return dataclasses.replace(self, **{n: float(getattr(self, n)) for n in LIMITS})

    @property
    def active(self) -> bool:
        """Whether any part is on."""
        return self.scale_max > 1 or any(
            getattr(self, n) > 0 for n in LIMITS if n != "scale_max")

    @property
    def thins(self) -> bool:
        """Whether a part that changes the network clouds' points is on (dropout, the
        extra U-drop, range noise)."""
        return self.dropout_max > 0 or self.drop_lowest_extra_max > 0 or self.range_noise_m > 0


def check_frame_gaps(gaps, what: str) -> tuple[int, ...]:
    """``gaps`` as a tuple of distinct integers >= 1, or ``ValueError`` naming ``what``."""
    ok = not isinstance(gaps, (int, str)) and all(
        isinstance(g, int) and not isinstance(g, bool) and g >= 1 for g in gaps)
    if not ok or not gaps or len(set(gaps)) != len(gaps):
        shown = list(gaps) if ok else gaps
        raise ValueError(f"{what} must be distinct integers >= 1, got {shown!r}")
    return tuple(gaps)
