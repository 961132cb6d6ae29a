"""rl-zoo3's hyperparameter files in: ``--config hyperparams/sac.yml:Pendulum-v1``.

An entry of rl-zoo3's ``hyperparams/<algo>.yml`` (keyed by env id) sets SB3's arguments on top
of SB3's defaults, with a few conventions of its own, each mapped here onto a config's fields:

- ``policy_kwargs: "dict(net_arch=[64, 64], activation_fn=nn.ReLU, log_std_init=-2,
  ortho_init=False)"``: a Python expression, read with :mod:`ast` (never evaluated); ``net_arch``
  as a list, or as ``dict(pi=..., vf=...)`` / ``[dict(pi=..., vf=...)]`` with the same widths
  for both (our networks have one list);
- SAC's ``ent_coef: auto`` / ``auto_0.1``: a learned temperature from 1.0 / 0.1, and a number a
  fixed one (SB3's meanings; our field for which is ``learn_ent_coef``);
- ``lin_X`` for ``learning_rate`` or ``clip_range``: a linear schedule from X down to 0 at the
  entry's ``n_timesteps`` (:mod:`algos.core.schedules`);
- ``n_timesteps`` is the schedules' horizon, not the run's budget (``--timesteps`` is), and
  ``policy`` must be ``MlpPolicy``.

Anything else, a key (``normalize``, ``frame_stack``, ``env_wrapper``...) or a policy argument
this project does not have, is refused by name, so a file never trains as something it is not.
"""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path
from typing import Any

import yaml

ZOO_SOURCE = re.compile(r"^(?P<path>.+\.ya?ml):(?P<entry>[^:/\\]+)$")
"""``FILE.yml:ENTRY``: an entry of an rl-zoo3 file, as ``--config`` names one."""
ACTIVATIONS = {"ReLU": "relu", "Tanh": "tanh", "ELU": "elu"}
"""``activation_fn`` (``nn.ReLU``) -> our ``activation``."""
POLICY_FIELDS = ("net_arch", "activation_fn", "log_std_init", "ortho_init")
"""The ``policy_kwargs`` taken (where the config has the field)."""
IGNORED = {"policy": "MlpPolicy"}
"""Keys every entry has, with the one value taken."""


def zoo_entry(source: str) -> tuple[Path, str] | None:
    """(file, entry) for a ``FILE.yml:ENTRY`` source, else None."""
    match = ZOO_SOURCE.match(str(source))
    return None if match is None else (Path(match["path"]), match["entry"])


def zoo_label(source: str) -> str | None:
    """``sac-Pendulum-v1`` for ``hyperparams/sac.yml:Pendulum-v1`` (a variant's name)."""
    found = zoo_entry(source)
    return None if found is None else f"{found[0].stem}-{found[1]}"


def read_entry(path: Path, entry: str) -> dict[str, Any]:
    """The entry's mapping (YAML anchors and ``<<`` merges resolved, as rl-zoo3 reads it)."""
    where = f"{path}:{entry}"
    if not path.is_file():
        raise ValueError(f"config file {str(path)!r} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise ValueError(f"rl-zoo3 file {str(path)!r} cannot be read: {error}") from None
    if not isinstance(data, dict) or entry not in data:
        known = sorted(data) if isinstance(data, dict) else []
        raise ValueError(f"{where}: the file has no entry {entry!r} (it has {known})")
    if not isinstance(data[entry], dict):
        raise ValueError(f"{where}: the entry is not a mapping of hyperparameters")
    return dict(data[entry])


def zoo_fields(source: str, config_class: type) -> dict[str, Any]:
    """The config fields an rl-zoo3 entry sets (on top of SB3's defaults, the ``sb3`` preset);
    ``ValueError`` names the file, the entry and the key that cannot be taken."""
    found = zoo_entry(source)
    if found is None:
        raise ValueError(f"{source!r} is not FILE.yml:ENTRY")
    path, entry = found
    where = f"{path}:{entry}"
    names = {f.name for f in dataclasses.fields(config_class)}
    hp = read_entry(path, entry)
    horizon = hp.pop("n_timesteps", None)
    fields: dict[str, Any] = {}
    for key, value in hp.items():
        if key in IGNORED:
            if value != IGNORED[key]:
                raise ValueError(f"{where}: {key}={value!r}; only {IGNORED[key]} is taken")
        elif key == "normalize" and value in (False, "False", "false"):
            continue
        elif key == "policy_kwargs":
            fields.update(policy_fields(value, names, where))
        elif key == "ent_coef" and (isinstance(value, str) or "learn_ent_coef" in names):
            fields.update(temperature(value, names, where))
        elif isinstance(value, str) and value.startswith("lin_"):
            if f"{key}_schedule" not in names:
                raise ValueError(f"{where}: {key}={value!r}: {key} has no schedule here")
            fields[key] = _number(value[4:], key, where)
            fields[f"{key}_schedule"] = "linear"
        elif key in names:
            fields[key] = value
        else:
            raise ValueError(f"{where}: {key} is an rl-zoo3 setting this project does not take "
                             "(remove it from a copy of the entry)")  # fmt: skip
    if any(k.endswith("_schedule") for k in fields):
        if horizon is None:
            raise ValueError(f"{where}: a lin_ schedule needs the entry's n_timesteps")
        fields["schedule_timesteps"] = int(float(horizon))
    return fields


def _number(text: str, key: str, where: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{where}: {key}: {text!r} is not a number") from None


def temperature(value: Any, names: set[str], where: str) -> dict[str, Any]:
    """SAC's ``ent_coef`` as SB3 reads it: ``auto`` / ``auto_X``, a temperature learned from
    1.0 / X; a number, a fixed one."""
    if not isinstance(value, str) and "learn_ent_coef" in names:
        return {"learn_ent_coef": False, "ent_coef": value}
    if "learn_ent_coef" not in names or not value.startswith("auto"):
        raise ValueError(f"{where}: ent_coef={value!r} is not a number this algorithm takes")
    start = 1.0 if value == "auto" else _number(value.removeprefix("auto_"), "ent_coef", where)
    return {"learn_ent_coef": True, "ent_coef": start}


def policy_fields(text: Any, names: set[str], where: str) -> dict[str, Any]:
    """The fields of a ``policy_kwargs`` string (``"dict(net_arch=[64, 64])"``), read as a
    syntax tree of literals and ``nn.X`` names: nothing in it is run."""
    try:
        tree = ast.parse(str(text).strip(), mode="eval").body
    except SyntaxError as error:
        raise ValueError(f"{where}: policy_kwargs cannot be read ({error.msg})") from None
    kwargs = _literal(tree, where)
    if not isinstance(kwargs, dict):
        raise ValueError(f"{where}: policy_kwargs must be dict(...), got {text!r}")
    fields: dict[str, Any] = {}
    for key, value in kwargs.items():
        if key not in POLICY_FIELDS or (key != "activation_fn" and key not in names):
            raise ValueError(f"{where}: policy_kwargs {key} is not a field of this agent")
        if key == "net_arch":
            fields["net_arch"] = _widths(value, where)
        elif key == "activation_fn":
            if value not in ACTIVATIONS:
                raise ValueError(f"{where}: activation_fn nn.{value}: this project has "
                                 f"{', '.join('nn.' + a for a in ACTIVATIONS)}")  # fmt: skip
            fields["activation"] = ACTIVATIONS[value]
        else:
            fields[key] = value
    return fields


def _widths(value: Any, where: str) -> tuple[int, ...]:
    """``[64, 64]``, ``dict(pi=[64, 64], vf=[64, 64])`` or ``[dict(pi=..., vf=...)]`` (SB3's
    older form): one list of widths, which both networks use here."""
    if isinstance(value, list) and len(value) == 1 and isinstance(value[0], dict):
        value = value[0]
    if isinstance(value, dict):
        lists = {tuple(v) for v in value.values()}
        if len(lists) != 1:
            raise ValueError(f"{where}: net_arch {value}: the networks here share one list of "
                             "widths")  # fmt: skip
        value = list(lists.pop())
    if not isinstance(value, list) or not all(isinstance(w, int) for w in value):
        raise ValueError(f"{where}: net_arch {value!r} is not a list of widths")
    return tuple(value)


def _literal(node: ast.AST, where: str) -> Any:
    """A literal, ``dict(k=v, ...)``, or the ``X`` of ``nn.X`` / ``th.nn.X`` / ``torch.nn.X``."""
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict":
        if node.args or any(k.arg is None for k in node.keywords):
            raise ValueError(f"{where}: policy_kwargs: dict() with keyword arguments only")
        return {k.arg: _literal(k.value, where) for k in node.keywords}
    if isinstance(node, ast.List):
        return [_literal(e, where) for e in node.elts]
    if isinstance(node, ast.Dict):
        if any(k is None for k in node.keys):
            raise ValueError(f"{where}: policy_kwargs: no ** in a dict")
        pairs = zip(node.keys, node.values, strict=True)
        return {_literal(k, where): _literal(v, where) for k, v in pairs if k is not None}
    if isinstance(node, ast.Attribute):
        inner = node.value
        parts = []
        while isinstance(inner, ast.Attribute):
            parts.append(inner.attr)
            inner = inner.value
        modules = (["nn"], ["th", "nn"], ["torch", "nn"])
        if isinstance(inner, ast.Name) and [inner.id, *reversed(parts)] in modules:
            return node.attr
    try:
        return ast.literal_eval(node)
    except ValueError:
        raise ValueError(
            f"{where}: policy_kwargs holds {ast.unparse(node)!r}, which is not a literal"
        ) from None
