"""Expand architecture.md §5.2 (the released checkpoints' key/shape listing) into tests/fixtures/released_keys.json.

    python tests/make_released_keys.py [ARCHITECTURE_MD] [OUT_JSON]

The listing is written for people, so this is a small parser for the notation it uses:

* `{i}`, `{r}`: an index whose range is given on the line (`i = 0..23`, `r = 1..3 only`) or, when a line
  gives none, the last range stated for that letter;
* `{frame,global}`, `conv{1,2}`: literal alternatives; `weight|bias`, `norm1|norm2 .weight|bias`: alternatives of
  one dotted segment;
* `{dpt}`: a set declared in the prose (`` `{dpt}` ∈ {point_head, depth_head} ``); a shape letter such as `D`
  is bound per set member by a comment (`# D = 4 point_head, 2 depth_head`);
* `key.weight (shape) .bias (shape)` and `key.a (shape) / b (shape)`: sibling tensors replacing the last segment;
  `key (shape)+bias`: `key.weight` plus `key.bias` of shape (shape[0],);
* `a.b.c (shape); d (shape); ...`: items after the first are relative to the first one (same parent, same
  `.weight` suffix);
* `PREFIX.* = DPT layout above for norm, projects.0-3, resize_layers.{0,1,3} (same shapes), ...`: copies those
  DPT entries under PREFIX; the indented lines that follow are relative to PREFIX. `(RCU1 only r=1..3)` limits
  `resConfUnit1` to that range;
* lines that start with `(` are notes, `# ...` are comments.

The output is a JSON list of [key, shape] in document order. It must reproduce the counts in §5.2's heading
(tests/test_convert.py asserts them, and the parameter totals).
"""
from __future__ import annotations

import itertools
import json
import pathlib
import re
import sys

HERE = pathlib.Path(__file__).resolve().parent
DEFAULT_SPEC = HERE.parent.parent / "shared" / "reference" / "architecture.md"
DEFAULT_OUT = HERE / "fixtures" / "released_keys.json"

ABBREVIATIONS = {"RCU": "resConfUnit"}  # used by the track-head shorthand "(RCU1 only r=1..3)"

_SHAPE = re.compile(r"\(\s*((?:\d+|[A-Z])(?:\s*,\s*(?:\d+|[A-Z]))*)\s*,?\s*\)")
_RANGE = re.compile(r"\b([a-z])\s*=\s*(\d+)\.\.(\d+)")
_CONSTRAINT = re.compile(r"\((\w+?)(\d+) only ([a-z])\s*=\s*(\d+)\.\.(\d+)\)")
_SET_DECL = re.compile(r"`\{(\w+)\}`\s*∈\s*\{([^}]*)\}")
_COPY = re.compile(r"^(\S+)\.\*\s*=\s*DPT layout above for (.*?)\s*\(same shapes\)")
_SIBLING = re.compile(r"\s*(?:/\s*)?(\.?[A-Za-z_]\w*)\s*(?=\()")


class SpecParseError(ValueError):
    """The listing uses notation this parser does not understand."""


def section_5_2(text: str) -> str:
    start = text.index("### 5.2")
    end = text.index("Layout conversions", start)
    return text[start:end]


def _split_top(text: str, sep: str) -> list[str]:
    """Split on `sep` outside braces."""
    out, depth, cur = [], 0, ""
    for ch in text:
        depth += ch == "{"
        depth -= ch == "}"
        if ch == sep and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    return out + [cur]


def _parse_shape(text: str) -> list:
    return [int(s) if s.isdigit() else s for s in (p.strip() for p in text.split(",")) if s]


def expand(pattern: str, ranges: dict, sets: dict) -> list[tuple[str, dict]]:
    """Expand one key pattern -> [(key, {variable: value})]."""
    m = re.search(r"\{([^}]*)\}", pattern)
    if m:
        inner = m.group(1)
        if "," in inner:
            values, var = [v.strip() for v in inner.split(",")], None
        elif inner in sets:
            values, var = sets[inner], inner
        elif inner in ranges:
            lo, hi = ranges[inner]
            values, var = [str(v) for v in range(lo, hi + 1)], inner
        else:
            raise SpecParseError(f"no range or set for {{{inner}}} in {pattern!r}")
        out = []
        for v in values:
            for key, binding in expand(pattern[:m.start()] + v + pattern[m.end():], ranges, sets):
                out.append((key, {**binding, **({var: v} if var else {})}))
        return out
    segments = [seg.split("|") for seg in pattern.split(".")]
    return [(".".join(choice), {}) for choice in itertools.product(*segments)]


def _with_last(key: str, last: str) -> str:
    return key.rsplit(".", 1)[0] + "." + last


class _Listing:
    def __init__(self):
        self.ranges: dict[str, tuple[int, int]] = {}
        self.sets: dict[str, list[str]] = {}
        self.entries: list[tuple[str, list]] = []  # expanded keys, in order
        self.templates: dict[str, list[tuple[str, list]]] = {}  # set variable -> entries relative to it

    def emit(self, pattern: str, shape: list, symbols: dict, constraints: list):
        for key, binding in expand(pattern, self.ranges, self.sets):
            if any(seg in key.split(".") and not lo <= int(binding.get(var, lo)) <= hi
                   for seg, var, lo, hi in constraints):
                continue
            resolved = []
            for dim in shape:
                if isinstance(dim, str):
                    bound = [v for member, v in symbols.get(dim, {}).items() if member in key.split(".")]
                    if len(bound) != 1:
                        raise SpecParseError(f"shape letter {dim} of {key} is not bound by a comment")
                    dim = bound[0]
                resolved.append(dim)
            self.entries.append((key, resolved))
        for var in self.sets:
            if pattern.startswith("{" + var + "}."):
                rel = pattern[len(var) + 3:]
                for key, _ in expand(rel, self.ranges, self.sets):
                    self.templates.setdefault(var, []).append((key, shape))

    def items(self, line: str, prefix: str, symbols: dict, constraints: list):
        """One listing line: `;`-separated items of `key (shape) [sibling (shape)]* [+bias]`."""
        first_stem = first_suffix = None
        for n, item in enumerate(_split_top(line, ";")):
            item = item.strip()
            m = re.match(r"(\S+)\s*", item)
            if not m:
                continue
            key, pos = m.group(1), m.end()
            shape_m = _SHAPE.match(item, pos)
            if not shape_m:
                raise SpecParseError(f"no shape after {key!r} in {line.strip()!r}")
            shape = _parse_shape(shape_m.group(1))
            pos = shape_m.end()
            plus_bias = item.startswith("+bias", pos)
            if n == 0:
                first_suffix = ".weight" if key.endswith(".weight") else ""
                first_stem = key[:-len(first_suffix)] if first_suffix else key
            else:
                parent = first_stem.rsplit(".", 1)[0] + "." if "." in first_stem else ""
                key = parent + key
                if first_suffix and not key.endswith((".weight", ".bias")):
                    key += first_suffix
            if plus_bias and not key.endswith(".weight"):
                key += ".weight"
            key = prefix + key
            self.emit(key, shape, symbols, constraints)
            if plus_bias:
                self.emit(_with_last(key, "bias"), shape[:1], symbols, constraints)
                pos += len("+bias")
            while True:
                sib = _SIBLING.match(item, pos)
                if not sib:
                    break
                shape_m = _SHAPE.match(item, sib.end())
                if not shape_m:
                    break
                self.emit(_with_last(key, sib.group(1).lstrip(".")), _parse_shape(shape_m.group(1)), symbols,
                          constraints)
                pos = shape_m.end()

    def copy_template(self, prefix: str, selectors: str, var: str = "dpt"):
        """`PREFIX.* = DPT layout above for a, b.0-3, c.{0,1,3}`: copy those template entries under PREFIX."""
        wanted = []
        for sel in _split_top(selectors, ","):
            sel = re.sub(r"(\d+)-(\d+)", lambda m: "{" + ",".join(map(str, range(int(m.group(1)),
                                                                                  int(m.group(2)) + 1))) + "}",
                         sel.strip())
            wanted += [k for k, _ in expand(sel, self.ranges, self.sets)]
        if var not in self.templates:
            raise SpecParseError(f"{prefix}.* copies the DPT layout before it is listed")
        for key, shape in self.templates[var]:
            if any(key == w or key.startswith(w + ".") for w in wanted):
                self.entries.append((prefix + "." + key, list(shape)))


def parse(section: str) -> list[tuple[str, list]]:
    """§5.2 markdown -> [(key, shape)]."""
    listing = _Listing()
    in_code, prefix = False, ""
    for raw in section.splitlines():
        if raw.strip().startswith("```"):
            in_code, prefix = not in_code, ""
            continue
        if not in_code:
            for var, values in _SET_DECL.findall(raw):
                listing.sets[var] = [v.strip() for v in values.split(",")]
            continue
        line, _, comment = raw.partition("#")
        if not line.strip() or line.strip().startswith("("):
            continue
        symbols = {}
        sym = re.match(r"\s*([A-Z])\s*=\s*(.*)", comment)
        if sym:
            symbols[sym.group(1)] = {member: int(v) for v, member in re.findall(r"(\d+)\s+(\w+)", sym.group(2))}
        copy = _COPY.match(line)
        if copy:
            prefix = copy.group(1) + "."
            listing.copy_template(copy.group(1), copy.group(2))
            continue
        constraints = [(ABBREVIATIONS.get(a, a) + d, var, int(lo), int(hi))
                       for a, d, var, lo, hi in _CONSTRAINT.findall(line)]
        line = _CONSTRAINT.sub("", line)
        for var, lo, hi in _RANGE.findall(line):
            listing.ranges[var] = (int(lo), int(hi))
        line = re.sub(r"(?<=[^\s)])\s+\.(?=\w)", ".", line)  # `norm1|norm2 .weight|bias` is one key
        if not raw[:1].isspace():
            prefix = ""
        if not _SHAPE.search(line):  # the wrapped prose of a `PREFIX.* = ...` line
            continue
        listing.items(line, prefix, symbols, constraints)
    keys = [k for k, _ in listing.entries]
    dupes = sorted({k for k in keys if keys.count(k) > 1})
    if dupes:
        raise SpecParseError(f"keys listed twice: {dupes[:5]}")
    return listing.entries


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    spec = pathlib.Path(argv[0]) if argv else DEFAULT_SPEC
    out = pathlib.Path(argv[1]) if len(argv) > 1 else DEFAULT_OUT
    entries = parse(section_5_2(spec.read_text()))
    out.write_text("[\n" + ",\n".join(json.dumps([k, s]) for k, s in entries) + "\n]\n")
    track = sum(k.startswith("track_head.") for k, _ in entries)
    print(f"wrote {out}: {len(entries)} tensors ({track} track_head, {len(entries) - track} without)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
