"""The stage contracts: what each stage kind is given, what it must produce, what must stay true.

One table, ``CONTRACTS`` (kind -> ``Contract``), derived from what the pipeline and the code
after it (rendering, ``save_result``/``load_result``, checkpoints, the reflectance stages)
rely on. ``svflash.testing.check_stage`` enforces it (``contract_problems``), ``svflash plugins
KIND/NAME`` prints it, and the README's table is ``contract_table()`` (a test keeps them equal).

Every kind's output must satisfy ``STATE_RULES`` (the fields it left alone included) and its
kind's own ``Contract.rules``; ``Contract.produces`` names the fields it must set (not None).
``Contract.needs`` is what the pipeline hands the stage when the kinds run in the default order
(``pipeline.stages``: observe, brdf, weights, normals, geometry); a stage that needs more must
say so with a ``UserError``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Tuple

import torch
from torch import Tensor

from svflash.brdf.options import FRESNEL_MODES, OPTIONAL_KEYS, REQUIRED_KEYS, model_problem
from svflash.types import Capture, State

__all__ = ["Rule", "Contract", "CONTRACTS", "STATE_RULES", "BRDF_MODEL_REQUIRED", "BRDF_MODEL_OPTIONAL",
           "FRESNEL_MODES", "contract_problems", "contract_table", "describe_contract", "kind_rules",
           "tolerance"]

BRDF_MODEL_REQUIRED = REQUIRED_KEYS  # what rendering reads (svflash.brdf.BrdfModel)
BRDF_MODEL_OPTIONAL = OPTIONAL_KEYS  # BrdfModel's other fields (brdf=free_diffuse)


@dataclass(frozen=True)
class Rule:
    """One invariant of a stage's output.

    Attributes:
        field: the ``State`` field it is about.
        text: the rule in words (the README's table, ``svflash plugins KIND/NAME``).
        problem: ``(before, after, capture) -> None`` when the rule holds, else what is wrong
            (a few words, after ``State.FIELD``). ``before`` is the input state (None for init).
    """
    field: str
    text: str
    problem: Callable[[Optional[State], State, Capture], Optional[str]]


@dataclass(frozen=True)
class Contract:
    """What a stage kind is given, must set and must keep true (see the module doc)."""
    kind: str
    needs: Tuple[str, ...]
    produces: Tuple[str, ...]
    rules: Tuple[Rule, ...] = ()
    note: str = ""
    declares: Tuple[str, ...] = ()  # fields its ``outputs`` must name besides ``produces`` (what it must change)

    @property
    def must_declare(self) -> Tuple[str, ...]:
        """The fields a stage of this kind must list in ``Stage.outputs`` (not checked for init)."""
        return tuple(dict.fromkeys(self.produces + self.declares))


def tolerance(tensor: Tensor) -> float:
    """Slack of the numeric rules for ``tensor``'s dtype: 1000 ulps of 1, at least 1e-6
    (1.2e-4 in float32, 1e-6 in float64)."""
    return max(1e-6, 1000 * torch.finfo(tensor.dtype).eps) if tensor.is_floating_point() else 0.0


def _first(mask: Tensor) -> int:
    """Index of the first True of a ``(N,)`` bool mask."""
    return int(mask.nonzero()[0, 0])


def _finite(name: str, tensor: Optional[Tensor]) -> Optional[str]:
    if tensor is None or bool(torch.isfinite(tensor).all()):
        return None
    bad = ~torch.isfinite(tensor.reshape(tensor.shape[0], -1)).all(-1) if tensor.ndim else torch.ones(1, dtype=bool)
    return f"has a NaN or infinite value ({name} row {_first(bad)})"


def _unit_rows(name: str, vectors: Tensor, rows: Optional[Tensor] = None) -> Optional[str]:
    """Whether the ``(N, 3)`` rows (those where bool ``rows`` is True, default all) have length 1."""
    problem = _finite(name, vectors)
    if problem:
        return problem
    lengths = vectors.norm(dim=-1)
    wrong = (lengths - 1).abs() > tolerance(vectors)
    if rows is not None:
        wrong &= rows
    if bool(wrong.any()):
        index = _first(wrong)
        return f"must hold unit vectors; row {index} has length {float(lengths[index]):.6g}"
    return None


# ----------------------------------------------------------------- every kind's output

def vertices_finite(before, after: State, capture) -> Optional[str]:
    return _finite("vertex", after.vertices)


def faces_present(before, after: State, capture) -> Optional[str]:
    return None if after.faces.shape[0] > 0 else "is empty: the mesh needs at least one face"


def normals_unit(before, after: State, capture) -> Optional[str]:
    """Shading normals of length 1 (a vertex in no face, whose geometric normal is zero, may
    have a zero one)."""
    if after.normals is None:
        return None
    used = torch.bincount(after.faces.reshape(-1), minlength=after.num_vertices) > 0
    return _unit_rows("vertex", after.normals, used.to(after.normals.device))


def basis_valid(before, after: State, capture: Capture) -> Optional[str]:
    """``(B, C, M + 1)``: C the photos' channels, M >= 2 NDF bins, finite and non-negative."""
    basis = after.basis
    if basis is None:
        return None
    channels = capture.photos.shape[1]
    if basis.shape[1] != channels:
        return f"has {basis.shape[1]} channels (shape {tuple(basis.shape)}), the photos {channels}"
    if basis.shape[2] < 3:
        return f"has shape {tuple(basis.shape)}: it needs a diffuse value and at least 2 NDF bins (M + 1 >= 3)"
    problem = _finite("basis", basis)
    if problem:
        return problem
    lowest = float(basis.min())
    if lowest < -tolerance(basis) * max(1.0, float(basis.abs().max())):
        return f"must be non-negative (rho_d and the NDF tables); its smallest value is {lowest:.6g}"
    return None


def weights_valid(before, after: State, capture) -> Optional[str]:
    """``(P, B)`` finite, non-negative; each row's first ``B - diffuse_bases`` weights sum to 1
    (the simplex; the trailing ``brdf_model["diffuse_bases"]`` are albedos, only >= 0)."""
    weights = after.weights
    if weights is None:
        return None
    problem = _finite("vertex", weights)
    if problem:
        return problem
    slack = tolerance(weights)
    if bool((weights < -slack).any()):
        row = _first((weights < -slack).any(-1))
        return f"must be non-negative; row {row} is {_values(weights[row])}"
    lobes = weights.shape[1] - _diffuse_bases(after)
    if lobes <= 0:
        return None
    sums = weights[:, :lobes].sum(-1)
    off = (sums - 1).abs() > 10 * slack
    if bool(off.any()):
        row = _first(off)
        return (f"rows must lie on the simplex (the first {lobes} weights sum to 1); row {row} sums to "
                f"{float(sums[row]):.6g}")
    return None


def _values(row: Tensor) -> str:
    return "[" + ", ".join(f"{float(v):.4g}" for v in row[:6]) + (", ...]" if len(row) > 6 else "]")


def _diffuse_bases(state: State) -> int:
    value = state.brdf_model.get("diffuse_bases", 0)
    return value if isinstance(value, int) and not isinstance(value, bool) else 0


def basis_with_weights(before, after: State, capture) -> Optional[str]:
    """``basis`` and ``weights`` come together (``load_result`` refuses a result with one)."""
    if (after.basis is None) == (after.weights is None):
        return None
    return "is set but State.weights is not" if after.weights is None else "is None but State.weights is set"


def brdf_model_valid(before, after: State, capture) -> Optional[str]:
    """Keys among ``BRDF_MODEL_REQUIRED + BRDF_MODEL_OPTIONAL`` (``svflash.brdf.BrdfModel.from_dict``
    takes them); known values (``svflash.brdf.options.model_problem``)."""
    return model_problem(after.brdf_model, after.basis.shape[0] if after.basis is not None else None)


def observations_valid(before, after: State, capture: Capture) -> Optional[str]:
    """Of this mesh in this capture's photos: indices in range, rows sorted by vertex then
    photo, unit light and view directions, positive flash distances, confidence in [0, 1]."""
    obs = after.observations
    if obs is None:
        return None
    if obs.num_photos != len(capture):
        return f"index {obs.num_photos} photos, the capture given to the stage has {len(capture)}"
    if len(obs) == 0:
        return None
    if int(obs.vertex.min()) < 0 or int(obs.vertex.max()) >= after.num_vertices:
        return f"vertex indices must lie in 0..{after.num_vertices - 1}"
    if int(obs.photo.min()) < 0 or int(obs.photo.max()) >= obs.num_photos:
        return f"photo indices must lie in 0..{obs.num_photos - 1}"
    key = obs.vertex * obs.num_photos + obs.photo
    if len(key) > 1 and bool((key[1:] < key[:-1]).any()):
        return f"rows must be sorted by vertex, then photo (row {_first(key[1:] < key[:-1]) + 1} is not)"
    for name in ("pixel", "radiance", "irradiance", "light_distance", "cos_light", "cos_view", "confidence"):
        problem = _finite(name, getattr(obs, name))
        if problem:
            return problem
    for name in ("light", "view"):
        problem = _unit_rows(name, getattr(obs, name))
        if problem:
            return f"{name} {problem}"
    if bool((obs.light_distance <= 0).any()):
        return f"light_distance must be positive (row {_first(obs.light_distance <= 0)})"
    outside = (obs.confidence < 0) | (obs.confidence > 1)
    if bool(outside.any()):
        return f"confidence must lie in [0, 1] (row {_first(outside)}: {float(obs.confidence[_first(outside)]):.4g})"
    return None


STATE_RULES: Tuple[Rule, ...] = (
    Rule("vertices", "finite", vertices_finite),
    Rule("faces", "at least one face", faces_present),
    Rule("normals", "if set: unit length (zero only at a vertex in no face)", normals_unit),
    Rule("basis", "if set: (B, C, M + 1), C = the photos' channels, M >= 2, finite, >= 0", basis_valid),
    Rule("weights", "if set: (P, B), finite, >= 0, the first B - brdf_model['diffuse_bases'] of each row sum to "
         "1 (the simplex)", weights_valid),
    Rule("basis", "set together with weights, or neither", basis_with_weights),
    Rule("brdf_model", f"keys among {', '.join(BRDF_MODEL_REQUIRED + BRDF_MODEL_OPTIONAL)}; fresnel "
         f"{' or '.join(FRESNEL_MODES)}; 0 <= diffuse_bases < B", brdf_model_valid),
    Rule("observations", "if set: of this mesh in the given capture's photos, sorted by vertex then photo, unit "
         "light/view, confidence in [0, 1]", observations_valid),
)


# -------------------------------------------------------------------- per kind

def iteration_zero(before, after: State, capture) -> Optional[str]:
    return None if after.iteration == 0 else f"is {after.iteration}; an init stage starts at 0"


def brdf_model_complete(before, after: State, capture) -> Optional[str]:
    missing = [key for key in BRDF_MODEL_REQUIRED if key not in after.brdf_model]
    return f"lacks {', '.join(missing)}: a brdf stage records the model its basis was fitted with" if missing else None


def observations_dropped(before, after: State, capture) -> Optional[str]:
    """The observations belong to the old positions: a geometry stage drops them (the next
    observe makes them anew; checkpoints leave them out)."""
    return None if after.observations is None else "must be None: the observations belong to the old mesh"


CONTRACTS: Dict[str, Contract] = {contract.kind: contract for contract in (
    Contract("init", needs=(), produces=("vertices", "faces"),
             rules=(Rule("iteration", "0", iteration_zero),),
             note="called with state=None and the training capture; prepare() may return another capture "
                  "directory to load (e.g. after SfM)"),
    Contract("observe", needs=("vertices", "faces"), produces=("observations",),
             note="runs first in every iteration: the other kinds' observations come from it"),
    Contract("brdf", needs=("vertices", "faces", "observations"), produces=("basis", "weights", "brdf_model"),
             rules=(Rule("brdf_model", f"holds {', '.join(BRDF_MODEL_REQUIRED)} (and optionally "
                         f"{', '.join(BRDF_MODEL_OPTIONAL)})", brdf_model_complete),),
             note="normals, basis and weights of the last iteration may be given as a start"),
    Contract("weights", needs=("vertices", "faces", "observations", "basis", "brdf_model"), produces=("weights",)),
    Contract("normals", needs=("vertices", "faces", "observations", "basis", "weights", "brdf_model"),
             produces=("normals",)),
    Contract("geometry", needs=("vertices", "faces", "normals"), produces=("vertices",),
             rules=(Rule("observations", "None (dropped: they belong to the old mesh)", observations_dropped),),
             note="may change the vertex count, carrying normals and weights to the new vertices; finish(capture, "
                  "state), called once on the kept result before it is written, may move its vertices only",
             declares=("observations",)),
)}


def contract_problems(kind: str, before: Optional[State], after: State, capture: Capture) -> List[Tuple[str, str]]:
    """``(field, what is wrong)`` for every rule of ``kind``'s contract that ``after`` breaks
    (produced fields left None, ``STATE_RULES``, the kind's rules); [] when it keeps them all."""
    contract = CONTRACTS[kind]
    problems = [(name, "is None; a " + kind + " stage must set it") for name in contract.produces
                if getattr(after, name) is None]
    for rule in STATE_RULES + contract.rules:
        if rule.field in dict(problems):
            continue
        problem = rule.problem(before, after, capture)
        if problem:
            problems.append((rule.field, problem))
    return problems


def _fields(names) -> str:
    return ", ".join(f"`{name}`" for name in names) or "(nothing: the capture)"


def kind_rules(kind: str) -> Tuple[Rule, ...]:
    """The rules that concern ``kind`` most: ``STATE_RULES`` of the fields it must set, then its own."""
    contract = CONTRACTS[kind]
    return tuple(rule for rule in STATE_RULES if rule.field in contract.produces) + contract.rules


def _rule_text(rule: Rule, contract: Contract) -> str:
    """A rule's text; "if set" dropped for a field the kind must set."""
    return rule.text.removeprefix("if set: ") if rule.field in contract.produces else rule.text


def contract_table() -> str:
    """The Markdown table of ``CONTRACTS`` (the README's "Stage contracts")."""
    lines = ["| kind | needs (given by the default order) | must set | must hold |", "|---|---|---|---|"]
    for kind, contract in CONTRACTS.items():
        rules = "; ".join(f"`{rule.field}`: {_rule_text(rule, contract)}" for rule in kind_rules(kind))
        holds = "; ".join(part for part in (rules, contract.note) if part)
        lines.append(f"| `{kind}` | {_fields(contract.needs)} | {_fields(contract.produces)} | {holds} |")
    lines += ["", "Every kind's output, the fields it did not change included:", ""]
    lines += [f"- `{rule.field}`: {rule.text}" for rule in STATE_RULES]
    return "\n".join(lines)


def describe_contract(kind: str) -> List[str]:
    """The contract of ``kind`` as lines for ``svflash plugins KIND/NAME``."""
    contract = CONTRACTS[kind]
    lines = [f"  needs:    {', '.join(contract.needs) or 'the capture only (state is None)'}",
             f"  must set: {', '.join(contract.produces)}"]
    lines += [f"  must hold: {rule.field}: {_rule_text(rule, contract)}" for rule in kind_rules(kind)]
    if contract.note:
        lines.append(f"  note:     {contract.note}")
    lines.append("  and every State rule (README, Stage contracts): " +
                 "; ".join(dict.fromkeys(rule.field for rule in STATE_RULES)))
    return lines
