"""Load-cell calibration: raw ADC counts to newtons, tare, scale and storage.

The conversion is linear, ``force_n = (counts - offset_counts) * newtons_per_count``,
and lives here only (the serial reader, the emulator and the ``calibrate``
command all call :meth:`Calibration.force_n` / :meth:`Calibration.counts`).

Storage: one JSON file per port, ``<data_dir>/calibration/<port-slug>.json``
(see :func:`calibration_path`). Because ``/dev/ttyACM0`` can change between
plug events, prefer a stable ``/dev/serial/by-id/...`` port name.

Default (no file stored): :meth:`Calibration.default`, the nominal setting of
the sketches in ``devices/firmware/``: the amplifier output spans 0-5 V for
0 to the rated capacity (``LOAD_CELL_CAPACITY_KGF``), the Arduino sums 16
10-bit ``analogRead`` values (0..16368 counts), so ``offset_counts = 0`` and
``newtons_per_count = capacity_n / 16368``. It is only a starting point: run
``sinusim calibrate`` before any measurement that matters.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from sinusim.controller.paper import GRAM_FORCE_N, LOAD_CELL_CAPACITY_KGF

#: Standard gravity [N/kg] (1 kgf = 1000 gf).
STANDARD_GRAVITY_N_PER_KG: float = 1000.0 * GRAM_FORCE_N
#: Rated load-cell capacity [N].
LOAD_CELL_CAPACITY_N: float = LOAD_CELL_CAPACITY_KGF * STANDARD_GRAVITY_N_PER_KG
#: Full scale of the sketches: 16 summed 10-bit ``analogRead`` values [counts].
SKETCH_FULL_SCALE_COUNTS: int = 16 * 1023
#: Smallest count change accepted between tare and the known weight [counts].
MIN_SPAN_COUNTS: float = 1.0
#: A scale more than this factor from the sketches' nominal one (either way) is refused: a 2-count span once
#: gave 1600x the nominal scale, and +-1 count of noise became +-10 N flipping sign every tick.
MAX_SCALE_FACTOR: float = 10.0
#: The weight's span must be at least this many standard deviations of the loaded readings.
MIN_SPAN_TO_NOISE: float = 10.0


@dataclass(frozen=True)
class Calibration:
    """Linear load-cell calibration.

    Parameters
    ----------
    offset_counts : float
        Reading with no load [counts], finite.
    newtons_per_count : float
        Scale [N/count], finite and non-zero (negative if the wiring is reversed).
    source : str
        Where it came from: ``"default"`` or ``"tare+scale"``.
    """

    offset_counts: float
    newtons_per_count: float
    source: str = "tare+scale"

    def __post_init__(self) -> None:
        if not math.isfinite(self.offset_counts):
            raise ValueError(f"offset_counts must be finite, got {self.offset_counts!r}")
        if not (math.isfinite(self.newtons_per_count) and self.newtons_per_count != 0.0):
            raise ValueError(
                f"newtons_per_count must be finite and non-zero, got {self.newtons_per_count!r}"
            )

    @classmethod
    def default(cls) -> Calibration:
        """The nominal calibration of the shipped sketches (see module docstring)."""
        return cls(0.0, LOAD_CELL_CAPACITY_N / SKETCH_FULL_SCALE_COUNTS, source="default")

    def force_n(self, counts: float) -> float:
        """Force [N] for a raw reading ``counts``."""
        return (counts - self.offset_counts) * self.newtons_per_count

    def counts(self, force_n: float) -> float:
        """Raw reading [counts, unrounded] that gives ``force_n`` [N]."""
        return self.offset_counts + force_n / self.newtons_per_count

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str) -> Calibration:
        """Parse :meth:`to_json` output; ``ValueError`` on anything else."""
        try:
            raw = json.loads(text)
            return cls(
                float(raw["offset_counts"]),
                float(raw["newtons_per_count"]),
                source=str(raw.get("source", "tare+scale")),
            )
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"not a calibration file: {exc}") from exc


def _mean_finite(samples: Sequence[float], what: str) -> float:
    if len(samples) == 0:
        raise ValueError(f"no {what} samples")
    values = [float(s) for s in samples]
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"non-finite value among the {what} samples")
    return math.fsum(values) / len(values)


def _std(samples: Sequence[float], mean: float) -> float:
    return math.sqrt(math.fsum((float(v) - mean) ** 2 for v in samples) / len(samples))


def tare(samples: Sequence[float]) -> float:
    """Offset [counts]: the mean of readings taken with no load.

    Raises
    ------
    ValueError
        If ``samples`` is empty or holds a non-finite value.
    """
    return _mean_finite(samples, "tare")


def scale_from_known_mass(
    samples: Sequence[float], mass_kg: float, offset: float, *, tare_samples: Sequence[float] | None = None
) -> Calibration:
    """Calibration from readings [counts] with a known mass [kg] on the cell.

    Parameters
    ----------
    samples : sequence of float
        Readings with the mass hanging on (or resting on) the cell [counts].
    mass_kg : float
        The known mass [kg], > 0 and within the rated capacity.
    offset : float
        The tare offset [counts] from :func:`tare`.
    tare_samples : sequence of float, optional
        The readings the offset came from: held to the same noise test as the loaded ones (a cell touched or
        swinging during the tare gives a wrong offset).

    Raises
    ------
    ValueError
        On an empty or non-finite sample set, a bad mass, or readings that did
        not move from the tare (the weight is not on the cell).
    """
    if not (math.isfinite(mass_kg) and 0.0 < mass_kg <= LOAD_CELL_CAPACITY_KGF):
        raise ValueError(
            f"mass_kg must be in (0, {LOAD_CELL_CAPACITY_KGF}] kg (the cell capacity), got {mass_kg!r}"
        )
    loaded = _mean_finite(samples, "loaded")
    span = loaded - offset
    if abs(span) < MIN_SPAN_COUNTS:
        raise ValueError(
            f"readings did not change with the weight on ({span:+.2f} counts); is it on the cell?"
        )
    noise = _std(samples, loaded)
    if abs(span) < MIN_SPAN_TO_NOISE * noise:
        raise ValueError(f"the readings vary by {noise:.1f} counts (std) for a span of {span:+.1f} counts: too noisy "
                         "to scale on; hold the weight still, or use a heavier one")
    if tare_samples is not None and abs(span) < MIN_SPAN_TO_NOISE * (tare_noise := _std(tare_samples, offset)):
        raise ValueError(f"the readings with no load varied by {tare_noise:.1f} counts (std) for a span of "
                         f"{span:+.1f} counts: the tare is not trustworthy; leave the cell untouched and still, "
                         "and tare again")
    newtons_per_count = mass_kg * STANDARD_GRAVITY_N_PER_KG / span
    nominal = Calibration.default().newtons_per_count
    factor = abs(newtons_per_count) / nominal
    if not 1.0 / MAX_SCALE_FACTOR <= factor <= MAX_SCALE_FACTOR:
        raise ValueError(f"the scale comes out at {newtons_per_count:.3g} N/count, {factor:.3g}x the sketch's nominal "
                         f"{nominal:.3g} (the weight moved the reading by {span:+.1f} counts); check the wiring, the "
                         "amplifier gain and the weight's mass")
    return Calibration(float(offset), newtons_per_count)


def port_slug(port: str) -> str:
    """File-name-safe form of a port name (``/dev/ttyACM0`` -> ``dev-ttyACM0``)."""
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", port).strip("-.")
    if not slug:
        raise ValueError(f"cannot derive a file name from port {port!r}")
    return slug


def calibration_path(data_dir: Path, port: str) -> Path:
    """``<data_dir>/calibration/<port-slug>.json``."""
    return Path(data_dir) / "calibration" / f"{port_slug(port)}.json"


def save_calibration(calibration: Calibration, data_dir: Path, port: str) -> Path:
    """Write ``calibration`` for ``port`` atomically and return the path."""
    path = calibration_path(data_dir, port)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(calibration.to_json(), encoding="utf-8")
    tmp.replace(path)
    return path


def load_calibration(data_dir: Path, port: str) -> Calibration | None:
    """The stored calibration for ``port``, or ``None`` if none is stored.

    Raises
    ------
    ValueError
        If a file exists but is not a valid calibration (names the file).
    """
    path = calibration_path(data_dir, port)
    if not path.exists():
        return None
    try:
        return Calibration.from_json(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def load_or_default(data_dir: Path, port: str) -> Calibration:
    """The stored calibration for ``port``, else :meth:`Calibration.default`."""
    stored = load_calibration(data_dir, port)
    return stored if stored is not None else Calibration.default()
