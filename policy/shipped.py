"""Shipped actors: bundles kept in the repository under `policy/actors/NAME.snakefly`, loadable by name.

`resolve_actor("w_smooth")` gives the shipped file; anything that looks like a path (has a directory
part or the `.snakefly` suffix, or names an existing file) is used as given. Standard library only, so
the companion computer can resolve names without the training stack.
"""

from __future__ import annotations

from pathlib import Path

from sim.errors import UserInputError

ACTORS_DIR = Path(__file__).resolve().parent / "actors"
DEFAULT_ACTOR = "w_smooth"
"""The actor `snakefly fly` and `snakefly bridge` fly when no --policy is given: the paper's full model."""
BUNDLE_SUFFIX = ".snakefly"


def shipped_names() -> list[str]:
    """Names of the shipped actors, sorted (empty if none is shipped yet)."""
    if not ACTORS_DIR.is_dir():
        return []
    return sorted(p.stem for p in ACTORS_DIR.glob(f"*{BUNDLE_SUFFIX}") if p.is_file())


def resolve_actor(name_or_path: str | Path) -> Path:
    """The bundle file for a shipped actor's name, or the path itself; UserInputError if neither exists."""
    text = str(name_or_path)
    as_path = Path(text)
    looks_like_path = isinstance(name_or_path, Path) or "/" in text or "\\" in text or text.endswith(BUNDLE_SUFFIX)
    if looks_like_path or as_path.is_file():
        if not as_path.is_file():
            raise UserInputError(f"policy {text!r}: no such bundle file; give a file written by `snakefly export` "
                                 f"(or `snakefly train`: runs/NAME/actor.snakefly), or a shipped actor's name")
        return as_path
    shipped = ACTORS_DIR / f"{text}{BUNDLE_SUFFIX}"
    if shipped.is_file():
        return shipped
    names = shipped_names()
    if not names:
        raise UserInputError(f"policy {text!r}: no actors are shipped yet ({ACTORS_DIR} holds no *{BUNDLE_SUFFIX} "
                             f"file); pass a bundle path instead, e.g. runs/NAME/actor.snakefly from `snakefly train`")
    raise UserInputError(f"policy {text!r}: not a shipped actor (shipped: {', '.join(names)}) and not a file; "
                         f"give one of those names or a bundle path")
