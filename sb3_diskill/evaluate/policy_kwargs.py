"""rl-zoo3's ``policy_kwargs`` strings read without ``eval``.

rl-zoo3's YAML gives ``policy_kwargs`` as Python source (``"dict(net_arch=[64], activation_fn=nn.Tanh)"``), which
its ``train`` evaluates. :func:`eval_policy_kwargs` walks the expression's syntax tree instead and allows literals,
``dict(...)`` / ``list(...)`` / ``tuple(...)`` and the activation and optimiser classes of torch, nothing else (no
builtins, no attribute access beyond those names), so that a spec file cannot run code.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Mapping
from typing import Any

from sb3_diskill.saving.codec import activation_classes, optimizer_classes

__all__ = ["eval_policy_kwargs"]


def _policy_names() -> dict[str, Any]:
    """Dotted names a ``policy_kwargs`` string may use: torch's activation and optimiser classes."""
    names: dict[str, Any] = {}
    for prefix in ("nn", "th.nn", "torch.nn"):
        names.update({f"{prefix}.{name}": obj for name, obj in activation_classes().items()})
    for prefix in ("th.optim", "torch.optim"):
        names.update({f"{prefix}.{name}": obj for name, obj in optimizer_classes().items()})
    return names


def _dotted(node: ast.expr) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        head = _dotted(node.value)
        return None if head is None else f"{head}.{node.attr}"
    return None


def _evaluate(node: ast.expr, names: Mapping[str, Any], text: str) -> Any:
    if isinstance(node, ast.Constant) and isinstance(node.value, (bool, int, float, str, type(None))):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        operand = _evaluate(node.operand, names, text)
        if isinstance(operand, (int, float)) and not isinstance(operand, bool):
            return -operand if isinstance(node.op, ast.USub) else operand
    if isinstance(node, (ast.List, ast.Tuple)):
        items = [_evaluate(e, names, text) for e in node.elts]
        return items if isinstance(node, ast.List) else tuple(items)
    if isinstance(node, ast.Dict) and None not in node.keys:
        pairs = zip(node.keys, node.values, strict=True)
        return {_evaluate(k, names, text): _evaluate(v, names, text) for k, v in pairs}  # type: ignore[arg-type]
    if isinstance(node, (ast.Name, ast.Attribute)):
        dotted = _dotted(node)
        if dotted is not None and dotted in names:
            return names[dotted]
        if dotted in ("True", "False", "None"):
            return {"True": True, "False": False, "None": None}[dotted]
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("dict", "list", "tuple"):
        args = [_evaluate(a, names, text) for a in node.args]
        kwargs = {}
        for keyword in node.keywords:
            if keyword.arg is None:
                raise ValueError(f"policy_kwargs {text!r}: ** unpacking is not allowed")
            kwargs[keyword.arg] = _evaluate(keyword.value, names, text)
        if node.func.id == "dict":
            if len(args) > 1 or (args and not isinstance(args[0], dict)):
                raise ValueError(f"policy_kwargs {text!r}: dict() takes keywords or one dict")
            return {**(args[0] if args else {}), **kwargs}
        if kwargs or len(args) > 1:
            raise ValueError(f"policy_kwargs {text!r}: {node.func.id}() takes one list or tuple")
        return list(*args) if node.func.id == "list" else tuple(*args)
    snippet = ast.get_source_segment(text, node) or type(node).__name__
    raise ValueError(
        f"policy_kwargs {text!r}: {snippet!r} is not allowed; policy_kwargs may hold literals, dict/list/tuple and "
        f"torch activation or optimiser classes (nn.Tanh, th.optim.Adam, ...)"
    )


def eval_policy_kwargs(text: str) -> dict[str, Any]:
    """rl-zoo3's ``policy_kwargs`` string as a dict, without ``eval``: literals, ``dict``/``list``/``tuple`` and
    torch's activation classes (``nn.Tanh``, ``th.nn.ReLU``, ``torch.nn.ELU``, ...) and optimiser classes
    (``th.optim.Adam``, ...) only.

    :param text: e.g. ``"dict(net_arch=dict(pi=[32, 32], vf=[32, 32]), activation_fn=nn.Tanh)"``
    :return: the keyword arguments
    :raises ValueError: anything else in the string (a call, a name, an attribute), naming it
    """
    if not isinstance(text, str):
        raise TypeError(f"policy_kwargs must be a string here, got {type(text).__name__}")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as error:
        raise ValueError(f"policy_kwargs {text!r} is not a Python expression: {error.msg}") from error
    value = _evaluate(tree.body, _policy_names(), text.strip())
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise ValueError(f"policy_kwargs {text!r} must evaluate to a dict with string keys, got {type(value).__name__}")
    if any(isinstance(v, float) and not math.isfinite(v) for v in value.values()):
        raise ValueError(f"policy_kwargs {text!r} holds a non-finite number")
    return value
