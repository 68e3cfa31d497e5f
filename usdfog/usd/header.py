"""The `subLayers = [...]` list of a .usda layer's header, edited in its text as a person would.

`fit --into` adds its layer to a shot that is under version control: rewriting the shot through
Sdf deletes its comments and re-orders its metadata (a noisy diff), so the sublayer list is edited
in the text and every other byte is kept. No pxr here: usd/write.py checks the result with Sdf.

The header is what follows `#usda 1.0`: comments, then an optional `( ... )` of layer metadata. The
scanner knows what can hide a bracket or a key there: strings ('...', "...", '''...''', \"\"\"...\"\"\"),
asset paths (@...@, @@@...@@@), and comments (#, //, /* */).
"""

from __future__ import annotations

import re

_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_:]*")


class HeaderError(ValueError):
    """The text's header is not one this module can edit (usd/write.py falls back to Sdf)."""


def _skip(text: str, i: int) -> int:
    """The index after the string, asset path or comment that starts at `i` (or `i` when none does)."""
    for quote in ('"""', "'''", "@@@"):
        if text.startswith(quote, i):
            end = text.find(quote, i + 3)
            if end < 0:
                raise HeaderError("an unterminated " + quote)
            return end + 3
    c = text[i]
    if c in "\"'":
        j = i + 1
        while j < len(text) and text[j] != c:
            if text[j] == "\\":
                j += 1
            elif text[j] == "\n":
                raise HeaderError("a string runs past its line")
            j += 1
        if j >= len(text):
            raise HeaderError("an unterminated string")
        return j + 1
    if c == "@":
        end = text.find("@", i + 1)
        if end < 0:
            raise HeaderError("an unterminated asset path")
        return end + 1
    if c == "#" or text.startswith("//", i):
        end = text.find("\n", i)
        return len(text) if end < 0 else end
    if text.startswith("/*", i):
        end = text.find("*/", i + 2)
        if end < 0:
            raise HeaderError("an unterminated /* comment")
        return end + 2
    return i


def _blank(text: str, i: int) -> int:
    """The index of the next character that is neither white space nor in a comment."""
    while i < len(text):
        if text[i].isspace():
            i += 1
        elif text[i] == "#" or text.startswith(("//", "/*"), i):
            i = _skip(text, i)
        else:
            break
    return i


def _close(text: str, i: int) -> int:
    """The index of the bracket that closes the one at `i` ( (, [ or { )."""
    pairs = {"(": ")", "[": "]", "{": "}"}
    stack = [pairs[text[i]]]
    i += 1
    while i < len(text):
        j = _skip(text, i)
        if j != i:
            i = j
            continue
        c = text[i]
        if c in pairs:
            stack.append(pairs[c])
        elif c in ")]}":
            if c != stack.pop():
                raise HeaderError("brackets that do not match")
            if not stack:
                return i
        i += 1
    raise HeaderError("a bracket that does not close")


def _asset(path: str) -> str:
    return f"@@@{path}@@@" if "@" in path else f"@{path}@"


def _entries(text: str, start: int, end: int) -> list[tuple[int, int, str]]:
    """The asset paths of a sublayer list between `start` and `end` (its brackets): (start, end of
    the entry: the path and any layer offset after it, the path)."""
    out = []
    i = _blank(text, start)
    while i < end:
        if text[i] != "@":
            raise HeaderError(f"a sublayer list entry that is not an asset path ({text[i:i + 20]!r})")
        j = _skip(text, i)
        path = text[i + 3:j - 3] if text.startswith("@@@", i) else text[i + 1:j - 1]
        k = _blank(text, j)
        if k < end and text[k] == "(":          # a layer offset: (offset = 10; scale = 2)
            j = _close(text, k) + 1
            k = _blank(text, j)
        out.append((i, j, path))
        if k < end and text[k] == ",":
            k = _blank(text, k + 1)
        elif k < end:
            raise HeaderError(f"a sublayer list with {text[k:k + 20]!r} between entries")
        i = k
    return out


def sublayers(text: str) -> list[str] | None:
    """The asset paths of the header's sublayer list (None: the header has none)."""
    found = _find(text)
    return None if found[1] is None else [p for _, _, p in _entries(text, found[1] + 1, found[2])]


def _find(text: str) -> tuple[tuple[int, int] | None, int | None, int | None]:
    """The metadata block's brackets (None: no block), and the sublayer list's (None: none)."""
    if not text.startswith("#usda"):
        raise HeaderError("not a .usda text layer (no #usda line)")
    first = text.find("\n")
    if first < 0:
        return None, None, None
    i = _blank(text, first + 1)
    if i >= len(text) or text[i] != "(":
        return None, None, None
    close = _close(text, i)
    j = i + 1
    while True:
        j = _blank(text, j)
        if j >= close:
            return (i, close), None, None
        word = _WORD.match(text, j)
        if word and word.group() == "subLayers":
            k = _blank(text, word.end())
            if k < close and text[k] == "=":
                k = _blank(text, k + 1)
                if k < close and text[k] == "[":
                    return (i, close), k, _close(text, k)
            raise HeaderError("subLayers is not followed by = [")
        k = _skip(text, j)
        if k != j:
            j = k
        elif text[j] in "([{":         # a value's brackets: a dictionary may hold any key
            j = _close(text, j) + 1
        else:
            j = word.end() if word else j + 1


def with_sublayer(text: str, path: str, replaces) -> str:
    """`text` with `path` the strongest sublayer: it takes the place of the first entry for which
    `replaces(entry)` is true (an earlier fit layer), later such entries go, and where there is none
    it is put first; nothing else changes. Added to a header without a sublayer list (or without a
    metadata block), a list is written in usdcat's layout."""
    block, open_, close = _find(text)
    if block is None:
        first = text.find("\n")
        if first < 0:
            return f"{text}\n(\n    subLayers = [\n        {_asset(path)}\n    ]\n)\n"
        return text[:first + 1] + f"(\n    subLayers = [\n        {_asset(path)}\n    ]\n)\n" + text[first + 1:]
    if open_ is None:
        start, end = block
        line_start = text.rfind("\n", 0, end) + 1
        if text[line_start:end].strip() == "":       # ")" on a line of its own: the list goes above it
            key = _blank(text, start + 1)
            indent = text[text.rfind("\n", 0, key) + 1:key] if key < end and "\n" in text[start:key] else "    "
            if indent.strip():
                indent = "    "
            addition = f"{indent}subLayers = [\n{indent}    {_asset(path)}\n{indent}]\n"
            return text[:line_start] + addition + text[line_start:]
        return text[:end] + f"\n    subLayers = [\n        {_asset(path)}\n    ]\n" + text[end:]
    entries = _entries(text, open_ + 1, close)
    old = [n for n, (_, _, p) in enumerate(entries) if replaces(p)]
    edits = []      # (start, end, replacement), applied from the back
    if old:
        s, _, _ = entries[old[0]]
        edits.append((s, _skip(text, s), _asset(path)))       # its layer offset, if any, stays
        # Stacked earlier fits go, each run of them with what follows it up to the next entry (a
        # run at the end: from the entry before it, which stays, so that no comma dangles).
        gone = set(old[1:])
        n = 0
        while n < len(entries):
            if n not in gone:
                n += 1
                continue
            last = n
            while last + 1 in gone:
                last += 1
            if last + 1 < len(entries):
                edits.append((entries[n][0], entries[last + 1][0], ""))
            else:
                edits.append((entries[n - 1][1], entries[last][1], ""))
            n = last + 1
    elif entries:
        first = entries[0][0]
        between = text[open_ + 1:first]
        sep = between[between.rfind("\n"):] if "\n" in between else " "
        edits.append((first, first, f"{_asset(path)},{sep}"))
    else:
        edits.append((open_ + 1, open_ + 1, _asset(path)))
    for s, e, r in sorted(edits, reverse=True):
        text = text[:s] + r + text[e:]
    return text
