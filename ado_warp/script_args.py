"""Command-line checks shared by the scripts in ``scripts/`` (soak, scaling, profile_cycle).

Each check either returns the parsed value or ends the program through ``parser.error`` (exit
code 2) with a message naming the option and the value, so that bad input never reaches a kernel.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["LIBRARY", "at_least", "impl_choices", "model_list", "warp_device"]

LIBRARY = ("m1", "m2", "m3")
"""The model library's names, in library order."""


def model_list(parser: argparse.ArgumentParser, option: str, text: str) -> tuple[str, ...]:
    """``text`` = "all" or a comma-separated list of library models -> their names."""
    names = LIBRARY if text == "all" else tuple(m.strip() for m in text.split(",") if m.strip())
    if not names or any(m not in LIBRARY for m in names):
        parser.error(f"{option} {text!r}: expected m1, m2, m3, a comma-separated list of them, or all")
    return names


def impl_choices(parser: argparse.ArgumentParser, option: str, items: list[str] | None) -> dict[str, str]:
    """Repeated ``MODEL=IMPL`` options (e.g. ``m3=fused``) -> {model: impl}; each implementation
    must be one the model offers (``IMPLS`` of the learned models; M1 has one)."""
    from ado_warp.models import REGISTRY

    out: dict[str, str] = {}
    for item in items or ():
        name, sep, impl = item.partition("=")
        offered = getattr(REGISTRY.get(name.strip()), "IMPLS", ())
        if not sep or impl.strip() not in offered:
            known = "; ".join(f"{m}: {', '.join(REGISTRY[m].IMPLS)}" for m in LIBRARY if hasattr(REGISTRY[m], "IMPLS"))
            parser.error(f"{option} {item!r}: expected MODEL=IMPL with one of ({known})")
        out[name.strip()] = impl.strip()
    return out


def at_least(parser: argparse.ArgumentParser, option: str, value, minimum, why: str = "") -> None:
    """Refuse ``value`` below ``minimum`` (``why`` is added to the message)."""
    if value < minimum:
        parser.error(f"{option} {value}: expected at least {minimum}" + (f" ({why})" if why else ""))


def warp_device(prog: str, name: str | None) -> str | None:
    """The Warp device called ``name`` (None: Warp's default) as a string, or None after printing
    why it cannot be used (the caller exits with 2)."""
    import warp as wp

    try:
        return str(wp.get_device(name))
    except (RuntimeError, ValueError) as e:
        print(f"{prog}: --device {name!r}: {e}", file=sys.stderr)
        return None
