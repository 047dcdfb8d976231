"""``svflash plugins [KIND/NAME] [json=FILE]``: the registered stages, or one stage's keys and contract."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import List

from svflash.config import CommandOptions, parse_options
from svflash.io.outputs import write_json_summary

__all__ = ["PluginsOptions", "stage_description", "command_plugins"]


@dataclass
class PluginsOptions(CommandOptions):
    """Options of ``svflash plugins [KIND/NAME]``: only the common ones (json=FILE: the table, or
    the one stage's description, as JSON). ``KIND/NAME`` (or ``KIND=NAME``, or ``NAME`` when one
    kind has it) describes one stage: its config keys and its kind's contract."""


def _stage_selection(arguments: List[str]) -> tuple:
    """``(stage names, the other arguments)``: a word without ``=``, or ``KIND=NAME`` with a
    stage kind as key, names a stage; the rest are ``PluginsOptions`` keys."""
    from svflash.registry import KINDS

    names = [a for a in arguments if "=" not in a or a.split("=", 1)[0] in KINDS]
    return names, [a for a in arguments if a not in names]


def stage_description(info) -> tuple:
    """``(lines, summary)`` of ``svflash plugins KIND/NAME``: the stage's doc, config keys (type,
    default, allowed values, help) and its kind's contract; the summary is for json=FILE."""
    import inspect

    from svflash.contracts import CONTRACTS, describe_contract, kind_rules
    from svflash.fieldhelp import field_docs, format_field_docs

    contract = CONTRACTS[info.kind]
    lines = [f"{info.kind}/{info.name}  (from {info.source})"]
    lines += [f"  {line}".rstrip() for line in inspect.cleandoc(info.cls.__doc__ or "").splitlines()]
    lines += ["", f"select it: svflash run {info.kind}={info.name} [{info.kind}.KEY=VALUE ...]",
              f"outputs (the State fields it may change): {', '.join(info.cls.outputs) or 'none'}"]
    keys = format_field_docs(info.cls.Config, info.kind)
    lines += ["", "config keys:", *(keys or ["  (none)"]), "", f"contract of a {info.kind} stage "
              "(README, Stage contracts; checked by svflash.testing.check_stage):", *describe_contract(info.kind)]
    summary = {"kind": info.kind, "name": info.name, "distribution": info.distribution, "source": info.source,
               "summary": info.summary, "outputs": list(info.cls.outputs),
               "config": [dataclasses.asdict(doc) for doc in field_docs(info.cls.Config, info.kind)],
               "contract": {"needs": list(contract.needs), "produces": list(contract.produces),
                            "rules": [{"field": r.field, "text": r.text} for r in kind_rules(info.kind)],
                            "note": contract.note}}
    return lines, summary


def command_plugins(arguments: List[str]) -> int:
    from svflash import registry
    from svflash.config import ConfigError

    names, arguments = _stage_selection(arguments)
    options = parse_options(PluginsOptions, arguments, "plugins")
    if len(names) > 1:
        raise ConfigError(f"`svflash plugins` describes one stage at a time, got {', '.join(names)}; "
                          "e.g. `svflash plugins geometry/nehab`")
    if names:
        lines, summary = stage_description(registry.find_stage(names[0]))
        print("\n".join(lines))
        write_json_summary(options.json, summary)
        return 0
    stages = registry.list_stages()
    failures = registry.failed_plugins()
    conflicts = registry.conflicts()
    rows = [("KIND", "NAME", "DISTRIBUTION", "DESCRIPTION")]
    rows += [(s.kind, s.name, s.distribution, s.summary) for s in stages]
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for row in rows:
        print("  ".join(value.ljust(width) for value, width in zip(row[:3], widths)) + "  " + row[3])
    for (kind, name), sources in conflicts.items():
        print(f"\nconflict: {kind}={name} is registered by {' and by '.join(sources)}")
    for failure in failures:
        print(f"\nplugin {failure.entry_point!r} from {failure.distribution} failed to load: {failure.error}")
    write_json_summary(options.json, {
        "stages": [{"kind": s.kind, "name": s.name, "distribution": s.distribution, "source": s.source,
                    "summary": s.summary} for s in stages],
        "failed": [{"entry_point": f.entry_point, "distribution": f.distribution, "error": f.error}
                   for f in failures],
        "conflicts": [{"kind": k, "name": n, "sources": s} for (k, n), s in conflicts.items()]})
    return 0

