"""``cvampose recipes [show NAME]``: list the shipped recipes, or print one with every stage's settings."""

from __future__ import annotations

import argparse

from cvampose.recipes import DEFAULT_RECIPE, load_recipe, recipe_names, show_recipe


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``recipes`` and ``recipes show NAME``."""
    p = sub.add_parser(
        "recipes",
        help="list the named settings (recipes), or show one",
        description="Recipes are named, versioned settings files shipped with the package, one per recipe; "
        "--recipe NAME picks one on `preprocess` and `train` (flags and --config win over it). Without "
        "--recipe the default recipe applies.",
        epilog="Example: cvampose recipes show cpu > my.yaml  (then: cvampose train cvae --config my.yaml ...)",
    )
    rsub = p.add_subparsers(dest="action", metavar="ACTION")
    show = rsub.add_parser("show", help="print one recipe: its description and every stage's resolved settings",
                           description="Print a recipe as YAML (readable back with --config).",
                           epilog="Example: cvampose recipes show paper")
    show.add_argument("name", metavar="NAME", help="recipe name (see `cvampose recipes`)")
    p.set_defaults(func=run, action=None)


def run(args: argparse.Namespace) -> int:
    """List the recipes (default marked) or print one."""
    if args.action == "show":
        print(show_recipe(args.name), end="")
        return 0
    for name in recipe_names():
        r = load_recipe(name)
        mark = " (default)" if name == DEFAULT_RECIPE else ""
        print(f"{name}{mark}  version {r.version}: {r.description}")
    return 0
