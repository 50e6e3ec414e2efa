"""`dialmat policies`: the policy variants, their encoders and MAT sites (builds none)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from benchmarks.cli.common import add_parser as add_command

if TYPE_CHECKING:
    from policies.config import MatConfig


def add_parser(sub) -> None:
    policies = add_command(
        sub,
        "policies",
        "list the policy variants, their encoders and MAT sites (builds none)",
        """\
examples:
  dialmat policies                  every variant, with the quick preset's MAT radii
  dialmat policies 'dialmat-*'      the ablations of DialMAT
  dialmat policies --preset decisive
                                    the radii the decisive preset trains with
""",
    )
    policies.add_argument("pattern", nargs="?", default=None, help="fnmatch filter")
    policies.add_argument("--preset", default="quick", help="whose radii to show (default: quick)")
    policies.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks.config import resolve
    from policies.variants import variant_infos

    rows = variant_infos(args.pattern)
    configs = [resolve(args.preset, info.name).policy for info in rows]  # errors before output
    width = max([len(info.name) for info in rows] + [4])
    print(f"{'name':<{width}}  {'text':<20}  {'image':<20}  {'MAT sites':<34}  description")
    for info, cfg in zip(rows, configs):
        text, image = " + ".join(cfg.text), " + ".join(cfg.image)
        sites = describe_sites(cfg.mat)
        print(f"{info.name:<{width}}  {text:<20}  {image:<20}  {sites:<34}  {info.description}")
    print(f"\n(MAT radius eps and step alpha per site under preset {args.preset!r})")
    return 0


def describe_sites(mat: MatConfig) -> str:
    """The sites that are on: for MAT grouped by their radius and step ("txt, ans eps 0.3 step
    0.3"), for another method its name and budget.

    >>> from policies.config import MatConfig
    >>> describe_sites(MatConfig(sites=("txt", "act")))
    'txt, act eps 1 step 1'
    >>> describe_sites(MatConfig(method="freelb", options=(("budget", 0.01),)))
    'txt, ans, img, act freelb budget 0.01'
    >>> describe_sites(MatConfig(sites=()))
    'none'
    """
    if not mat.sites:
        return "none"
    if mat.method not in ("moment", "random"):
        budget = dict(mat.options).get("budget")
        return f"{', '.join(mat.sites)} {mat.method}" + (
            "" if budget is None else f" budget {budget:g}"
        )
    groups: dict[tuple[float, float], list[str]] = {}
    for site, cfg in mat.on().items():
        groups.setdefault((cfg.eps, cfg.step_size), []).append(site)
    return "; ".join(f"{', '.join(s)} eps {e:g} step {a:g}" for (e, a), s in groups.items())
