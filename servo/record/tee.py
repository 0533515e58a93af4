"""One run's telemetry calls given to several takers (the recording, the ROS 2 peer)."""

from __future__ import annotations

__all__ = ["Tee", "tee"]


class Tee:
    """The recorder calls a run makes (``cycle``, ``supervisors``, ``event``,
    ``image_jpeg``, ``estimate``), each passed on to every taker in turn."""

    def __init__(self, *takers) -> None:
        self.takers = takers

    def cycle(self, *args, **kw) -> None:
        for r in self.takers:
            r.cycle(*args, **kw)

    def supervisors(self, *args) -> None:
        for r in self.takers:
            r.supervisors(*args)

    def event(self, *args) -> None:
        for r in self.takers:
            r.event(*args)

    def image_jpeg(self, *args, **kw) -> None:
        for r in self.takers:
            r.image_jpeg(*args, **kw)

    def estimate(self, *args, **kw) -> None:
        for r in self.takers:
            r.estimate(*args, **kw)


def tee(*takers):
    """The takers that are there (not None): None, the one, or a `Tee` of them."""
    present = [t for t in takers if t is not None]
    if not present:
        return None
    return present[0] if len(present) == 1 else Tee(*present)
