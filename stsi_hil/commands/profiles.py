"""``stsi profiles``: the profile folders searched and every profile a name can reach.

A name (``--table nbut``) is looked up in the folders of
:func:`stsi_physics.schema.profile_path`, first match wins: those of ``--profiles DIR``,
then those of ``STSI_PROFILE_PATH`` (``os.pathsep``-separated), then the shipped ones. A lab
keeps its own tables, specimens, test and certification profiles and records in a folder
of the same layout (``tables/``, ``specimens/``, ``tests/``, ``certification/``,
``records/``).
"""

from __future__ import annotations

import tomllib

from rich.console import Console
from rich.table import Table

from stsi_hil.commands import add_command, show
from stsi_physics.schema import PROFILE_FOLDERS, known_profiles, profile_path

# the head section of each kind of profile, where its description is
_HEAD = {
    "tables": "table",
    "specimens": "specimen",
    "tests": "test",
    "certification": "certification",
}


def register(sub) -> None:
    p = add_command(
        sub,
        "profiles",
        "List the profile folders searched (--profiles DIR, STSI_PROFILE_PATH, the shipped "
        "profiles; the first that has a name wins) and every table, specimen, test and "
        "certification profile and record found in them.",
    )
    p.add_argument("--json", action="store_true", help="print the listing as JSON")
    p.set_defaults(func=cmd_profiles)


def _description(folder: str, path) -> str:
    if folder not in _HEAD:
        return ""
    try:
        head = tomllib.loads(path.read_text(encoding="utf-8")).get(_HEAD[folder], {})
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return "(not valid TOML)"
    text = head.get("description", "") if isinstance(head, dict) else ""
    return text if isinstance(text, str) else ""


def listing() -> dict:
    """The search path and the profiles of each kind (JSON-ready)."""
    out = {
        "search_path": [{"folder": str(p), "from": origin} for p, origin in profile_path()],
        "profiles": {},
    }
    for folder, kind in PROFILE_FOLDERS.items():
        rows, seen = [], set()
        for name, path, origin in known_profiles(folder, "*" if folder == "records" else "*.toml"):
            key = path.name if folder == "records" else name
            rows.append(
                {
                    "name": path.name if folder == "records" else name,
                    "kind": kind,
                    "file": str(path),
                    "from": origin,
                    "shadowed": key in seen,
                    "description": _description(folder, path),
                }
            )
            seen.add(key)
        out["profiles"][folder] = rows
    return out


def cmd_profiles(args) -> int:
    show(listing(), args.json, _print)
    return 0


def _print(d: dict) -> None:
    c = Console()
    c.print("[bold]profile folders[/bold], searched in this order (the first with a name wins):")
    for i, e in enumerate(d["search_path"], start=1):
        c.print(f"  {i}. {e['folder']}  ({e['from']})")
    t = Table()
    for col in ("kind", "name", "from", "description"):
        t.add_column(col)
    for rows in d["profiles"].values():
        for r in rows:
            origin = r["from"] + (" — shadowed by the one above" if r["shadowed"] else "")
            name = f"[dim]{r['name']}[/dim]" if r["shadowed"] else r["name"]
            t.add_row(r["kind"], name, origin, r["description"])
    c.print(t)
