"""The BRDF model's options, one type for fitting, rendering and export: :class:`BrdfModel`.

A brdf stage records the model its basis was fitted with in ``State.brdf_model``, a plain dict
(``BrdfModel.as_dict``); ``basis.json`` and checkpoints keep exactly its keys, and a third-party
stage may write the dict itself. :meth:`BrdfModel.of` (``from_dict``) is where the dict becomes
options, checked: unknown keys and bad values raise :class:`BrdfModelError` with the same words
as the stage contract (``svflash.contracts``), which checks the dicts with :func:`model_problem`.

Keys (``KEYS``): ``fresnel``, ``ior``, ``cutoff_degrees`` (``REQUIRED_KEYS``: every brdf stage
records them) and ``diffuse_bases``, ``retro`` (``OPTIONAL_KEYS``: beyond the paper's model, for
``brdf=free_diffuse``). An absent key takes its default, so ``{}`` is the paper's model. The
number of NDF bins is not a key: it is the basis's (``basis.shape[2] - 1``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Iterable, Optional, Tuple

from svflash.errors import UserError

from .ndf import DEFAULT_NUM_BINS

if TYPE_CHECKING:
    from svflash.types import State

__all__ = ["BrdfModel", "BrdfModelError", "model_problem", "KEYS", "REQUIRED_KEYS", "OPTIONAL_KEYS",
           "FRESNEL_MODES"]

REQUIRED_KEYS = ("fresnel", "ior", "cutoff_degrees")  # what rendering reads: a brdf stage records them
OPTIONAL_KEYS = ("diffuse_bases", "retro")            # beyond the paper's model (brdf=free_diffuse)
KEYS = REQUIRED_KEYS + OPTIONAL_KEYS
FRESNEL_MODES = ("constant", "schlick")               # svflash.brdf.cook_torrance


class BrdfModelError(UserError, ValueError):
    """A ``State.brdf_model`` (or ``BrdfModel``) with an unknown key or a bad value."""


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _value_problem(model: dict, bases: Optional[int]) -> Optional[str]:
    """What is wrong with the values of ``model``'s keys (absent ones take their defaults)."""
    if "fresnel" in model and model["fresnel"] not in FRESNEL_MODES:
        return f"fresnel={model['fresnel']!r}; use one of {', '.join(FRESNEL_MODES)}"
    for key in ("ior", "cutoff_degrees"):
        if key in model and not _is_number(model[key]):
            return f"{key}={model[key]!r} must be a finite number"
    count = model.get("diffuse_bases", 0)
    if not isinstance(count, int) or isinstance(count, bool) or count < 0 or (bases is not None and count >= bases):
        return f"diffuse_bases={count!r} must be an int from 0 to the number of bases - 1 ({bases})"
    retro = model.get("retro", (0.0, 0.0))
    if not isinstance(retro, (list, tuple)) or len(retro) != 2 or not all(_is_number(v) for v in retro):
        return f"retro={retro!r} must be two numbers (a, b)"
    return None


def model_problem(model, bases: Optional[int] = None) -> Optional[str]:
    """What is wrong with a ``State.brdf_model`` (a few words, to follow its name), or None:
    a dict, keys among ``KEYS``, known values; ``bases``: the number of bases when known
    (``diffuse_bases`` must be below it)."""
    if not isinstance(model, dict):
        return f"must be a dict, got {type(model).__name__}"
    unknown = sorted(set(model) - set(KEYS))
    if unknown:
        return (f"has unknown keys {unknown}; allowed: {', '.join(KEYS)} "
                "(BrdfModel's fields, without num_bins)")
    return _value_problem(model, bases)


@dataclass(frozen=True, kw_only=True)
class BrdfModel:
    """The BRDF model's options (the defaults are the paper's model; an ablation may change them).

    ``num_bins``: the NDF bins M of the basis tables. ``cutoff_degrees``: D = 0 above this
    half-angle. ``fresnel``: ``"constant"`` (F absorbed in ρs) or ``"schlick"`` with ``ior``.
    ``diffuse_bases``: how many trailing bases are fixed unit diffuse reflectors, one per
    colour channel (``svflash.reflectance.unit_diffuse_bases``), whose weights are then the
    vertex's diffuse albedo (>= 0) while the other bases' weights lie on the simplex
    (``brdf=free_diffuse``); 0 for the paper's coupled bases, whose weights all lie on the
    simplex. ``retro``: ``(a, b)`` of the diffuse term's angular shape
    (``svflash.brdf.diffuse_factor``; ``(0, 0)``, Lambertian, in the paper's model).
    """
    num_bins: int = DEFAULT_NUM_BINS
    cutoff_degrees: float = 60.0
    fresnel: str = "constant"
    ior: float = 1.5
    diffuse_bases: int = 0
    retro: Tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        problem = _value_problem({key: getattr(self, key) for key in KEYS}, None)
        if problem:
            raise BrdfModelError(f"BrdfModel: {problem}")
        object.__setattr__(self, "retro", tuple(float(v) for v in self.retro))

    @property
    def cutoff(self) -> float:
        """The NDF cut-off in radians."""
        return math.radians(self.cutoff_degrees)

    def brdf_kwargs(self) -> dict:
        """The model's keyword options of ``svflash.brdf`` (``design_rows``, ``shade``, ...)."""
        return {"cutoff": self.cutoff, "fresnel": self.fresnel, "ior": self.ior, "retro": self.retro}

    @classmethod
    def from_dict(cls, model: dict, num_bins: int = DEFAULT_NUM_BINS) -> "BrdfModel":
        """The options a ``State.brdf_model`` dict records (absent keys: the defaults).
        Raises ``BrdfModelError`` naming what is wrong (``model_problem``)."""
        problem = model_problem(model)
        if problem:
            raise BrdfModelError(f"brdf_model {problem}")
        return cls(num_bins=num_bins, **model)

    @classmethod
    def of(cls, state: "State") -> "BrdfModel":
        """The options ``state.basis`` was fitted with: ``from_dict(state.brdf_model)`` with the
        basis's bins (the default when the state has no basis)."""
        bins = state.basis.shape[2] - 1 if state.basis is not None else DEFAULT_NUM_BINS
        return cls.from_dict(state.brdf_model, bins)

    def as_dict(self, keys: Optional[Iterable[str]] = None) -> dict:
        """The ``State.brdf_model`` dict of these options (``retro`` as a list), as a brdf stage
        records it: ``keys`` (in the fields' order), by default ``REQUIRED_KEYS`` and, unless
        this is the paper's model (no diffuse bases, Lambertian), ``OPTIONAL_KEYS``."""
        if keys is None:
            paper = self.diffuse_bases == 0 and self.retro == (0.0, 0.0)
            keys = REQUIRED_KEYS if paper else KEYS
        wanted = set(keys)
        return {f.name: list(getattr(self, f.name)) if f.name == "retro" else getattr(self, f.name)
                for f in fields(self) if f.name in wanted}
