"""hloc-style image pairs files.

A pairs file holds one ``query db`` pair per line, the two image names separated by whitespace
(names cannot contain spaces). Order is significant: retrieval writes the database images of a
query best first, and localization keeps that order. Blank lines and lines starting with ``#``
are skipped.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from ..utils.fs import atomic_write_text

Pair = tuple[str, str]


class PairsFormatError(ValueError):
    """A pairs file line that is not exactly two whitespace-separated names."""


def parse_pairs(path: str | Path) -> list[Pair]:
    """Read a pairs file into a list of ``(query, db)`` name pairs, file order kept.

    Raises:
        FileNotFoundError: the file does not exist.
        PairsFormatError: a non-comment line does not hold exactly two names; the message
            names the file and the 1-based line number.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Pairs file not found: {path}")
    pairs: list[Pair] = []
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise PairsFormatError(f"{path}: not UTF-8 text (byte {err.start}: {err.reason}); "
                               "save the pairs file as UTF-8") from None
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.split()
        if len(fields) != 2:
            raise PairsFormatError(
                f"{path}:{lineno}: expected 'query db' (2 names), got {len(fields)} "
                f"field(s): {stripped!r}"
            )
        pairs.append((fields[0], fields[1]))
    return pairs


def write_pairs(path: str | Path, pairs: Iterable[Pair]) -> Path:
    """Write ``(query, db)`` pairs, one ``query db`` line each, in the given order (atomically:
    a reader sees the old file or the whole new one).

    Raises:
        ValueError: a name is empty or contains whitespace (it could not be read back).
    """
    path = Path(path)
    lines = []
    for i, pair in enumerate(pairs):
        if len(pair) != 2:
            raise ValueError(f"Pair {i} for {path} has {len(pair)} elements, expected 2")
        for name in pair:
            if not name or any(c.isspace() for c in name):
                raise ValueError(f"Pair {i} for {path}: image name {name!r} is empty or has whitespace")
        lines.append(f"{pair[0]} {pair[1]}\n")
    return atomic_write_text(path, "".join(lines))


def unique_pairs(pairs: Iterable[Pair]) -> list[Pair]:
    """Drop pairs already seen in either order, keeping the first occurrence and the order.

    ``(a, b)`` and ``(b, a)`` count as the same pair (matching is symmetric); exact repeats are
    dropped too. Self pairs ``(a, a)`` are kept once.
    """
    seen: set[frozenset[str]] = set()
    out: list[Pair] = []
    for q, r in pairs:
        key = frozenset((q, r))
        if key in seen:
            continue
        seen.add(key)
        out.append((q, r))
    return out


def pairs_by_query(pairs: Iterable[Pair]) -> dict[str, list[str]]:
    """Group pairs by query: ``{query: [db, ...]}`` with both queries and db lists in file order."""
    grouped: dict[str, list[str]] = {}
    for q, r in pairs:
        grouped.setdefault(q, []).append(r)
    return grouped
