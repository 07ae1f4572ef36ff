"""The public API of the library crates, one item per line, against a committed snapshot.

    python -m gctnet_tools.public_api --check    # CI: fails, with the diff, on any change
    python -m gctnet_tools.public_api --write    # after an intended change: new snapshots

Reads rustdoc's JSON output (`cargo rustdoc -- --output-format json`, an unstable flag,
enabled on the stable toolchain with RUSTC_BOOTSTRAP=1) and lists every item a user of
the crate can name: its public path (re-exports followed), its kind, the fields of
structs and the variants of enums, `#[non_exhaustive]`, function and method signatures,
and the traits each type implements. A line that disappears or changes is a breaking
change; a line that appears is an addition. Snapshots: docs/public-api/CRATE.txt.
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SNAPSHOTS = REPO / "docs" / "public-api"
# The crates a matcher depends on, with the features their snapshot is taken with.
CRATES = {
    "gctnet": "bundled-weights,eval,images",
    "gctnet-geometry": "",
}
FORMAT_VERSIONS = {57}
# Traits every type gets from the standard library or a blanket impl; listed, they
# would only add noise.
SKIPPED_TRAITS = {
    "Any",
    "Borrow",
    "BorrowMut",
    "CloneToUninit",
    "From",
    "Into",
    "TryFrom",
    "TryInto",
    "ToOwned",
    "Freeze",
    "RefUnwindSafe",
    "UnwindSafe",
    "Unpin",
    "Send",
    "Sync",
    "ToString",
    "StructuralPartialEq",
}


def rustdoc_json(crate: str, features: str) -> dict:
    cmd = ["cargo", "rustdoc", "-q", "-p", crate, "--lib"]
    if features:
        cmd += ["--features", features]
    cmd += ["--", "-Z", "unstable-options", "--output-format", "json"]
    env = dict(os.environ, RUSTC_BOOTSTRAP="1")
    subprocess.run(cmd, cwd=REPO, env=env, check=True)
    path = REPO / "target" / "doc" / f"{crate.replace('-', '_')}.json"
    doc = json.loads(path.read_text())
    if doc["format_version"] not in FORMAT_VERSIONS:
        sys.exit(
            f"{path}: rustdoc JSON format {doc['format_version']}, this script reads "
            f"{sorted(FORMAT_VERSIONS)}: update it for the new toolchain"
        )
    return doc


def render_type(t) -> str:
    """A type of rustdoc's JSON as Rust source spells it (paths by their last segment)."""
    if t is None:
        return "()"
    ((kind, v),) = t.items()
    if kind == "primitive":
        return v
    if kind == "generic":
        return v
    if kind == "resolved_path":
        name = v["path"].split("::")[-1]
        return name + render_args(v.get("args"))
    if kind == "borrowed_ref":
        lt = f"{v['lifetime']} " if v.get("lifetime") else ""
        mut = "mut " if v["is_mutable"] else ""
        return f"&{lt}{mut}{render_type(v['type'])}"
    if kind == "raw_pointer":
        return f"*{'mut' if v['is_mutable'] else 'const'} {render_type(v['type'])}"
    if kind == "slice":
        return f"[{render_type(v)}]"
    if kind == "array":
        return f"[{render_type(v['type'])}; {v['len']}]"
    if kind == "tuple":
        return "(" + ", ".join(render_type(x) for x in v) + ")"
    if kind == "impl_trait":
        return "impl " + " + ".join(render_bound(b) for b in v)
    if kind == "dyn_trait":
        return "dyn " + " + ".join(
            p["trait"]["path"].split("::")[-1] + render_args(p["trait"].get("args"))
            for p in v["traits"]
        )
    if kind == "qualified_path":
        return f"<{render_type(v['self_type'])}>::{v['name']}"
    return kind


def render_args(args) -> str:
    if not args:
        return ""
    if "angle_bracketed" in args:
        parts = []
        for a in args["angle_bracketed"]["args"]:
            if "type" in a:
                parts.append(render_type(a["type"]))
            elif "lifetime" in a:
                parts.append(a["lifetime"])
            elif "const" in a:
                parts.append(str(a["const"].get("expr", "_")))
        for c in args["angle_bracketed"].get("constraints", []):
            binding = c.get("binding", {})
            if "equality" in binding and "type" in binding["equality"]:
                parts.append(
                    f"{c['name']} = {render_type(binding['equality']['type'])}"
                )
        return "<" + ", ".join(parts) + ">" if parts else ""
    if "parenthesized" in args:
        p = args["parenthesized"]
        out = f" -> {render_type(p['output'])}" if p.get("output") else ""
        return "(" + ", ".join(render_type(x) for x in p["inputs"]) + ")" + out
    return ""


def render_bound(b) -> str:
    if "trait_bound" in b:
        tr = b["trait_bound"]["trait"]
        maybe = "?" if b["trait_bound"].get("modifier") == "maybe" else ""
        return maybe + tr["path"].split("::")[-1] + render_args(tr.get("args"))
    if "outlives" in b:
        return b["outlives"]
    return "?"


def render_param(name: str, t) -> str:
    """A parameter; the receiver as `self`, `&self` or `&mut self`."""
    if name == "self":
        ty = render_type(t)
        return {"Self": "self", "&Self": "&self", "&mut Self": "&mut self"}.get(
            ty, f"self: {ty}"
        )
    return f"{name}: {render_type(t)}"


def render_sig(name: str, f: dict) -> str:
    sig = f["sig"]
    params = f["generics"]["params"]
    generics = [
        p["name"]
        + (
            ": " + " + ".join(render_bound(b) for b in p["kind"]["type"]["bounds"])
            if "type" in p["kind"] and p["kind"]["type"]["bounds"]
            else ""
        )
        for p in params
        if not p["kind"].get("type", {}).get("is_synthetic", False)
        and "lifetime" not in p["kind"]
    ]
    g = f"<{', '.join(generics)}>" if generics else ""
    inputs = ", ".join(render_param(name_, t) for name_, t in sig["inputs"])
    out = f" -> {render_type(sig['output'])}" if sig["output"] is not None else ""
    return f"fn {name}{g}({inputs}){out}"


class Walker:
    def __init__(self, doc: dict):
        self.index = doc["index"]
        self.lines: set[str] = set()
        self.seen: set[tuple[str, int]] = set()

    def item(self, id_) -> dict | None:
        return self.index.get(str(id_))

    def walk(self, id_, path: str):
        item = self.item(id_)
        if item is None or item["crate_id"] != 0:
            # Re-exported from another crate: named, not expanded.
            return
        if (path, id_) in self.seen:
            return
        self.seen.add((path, id_))
        ((kind, inner),) = item["inner"].items()
        attrs = (
            " #[non_exhaustive]" if "non_exhaustive" in item.get("attrs", []) else ""
        )
        if kind == "module":
            self.lines.add(f"mod {path}")
            for child in inner["items"]:
                c = self.item(child)
                if c is None or c.get("visibility") != "public":
                    continue
                ((ck, cv),) = c["inner"].items()
                if ck == "use":
                    if cv["id"] is None:
                        continue
                    target = self.item(cv["id"])
                    if target is None or target["crate_id"] != 0:
                        self.lines.add(f"pub use {path}::{cv['name']} = {cv['source']}")
                        continue
                    if cv["is_glob"]:
                        ((tk, tv),) = target["inner"].items()
                        for gc in tv.get("items", []):
                            g = self.item(gc)
                            if g and g.get("visibility") == "public" and g.get("name"):
                                self.walk(gc, f"{path}::{g['name']}")
                        continue
                    self.walk(cv["id"], f"{path}::{cv['name']}")
                elif c.get("name"):
                    self.walk(child, f"{path}::{c['name']}")
        elif kind == "struct":
            self.lines.add(f"struct {path}{attrs}")
            sk = inner["kind"]
            if isinstance(sk, dict) and "plain" in sk:
                for fid in sk["plain"]["fields"]:
                    f = self.item(fid)
                    if f and f.get("visibility") == "public":
                        self.lines.add(
                            f"struct {path} field {f['name']}: {render_type(f['inner']['struct_field'])}"
                        )
            elif isinstance(sk, dict) and "tuple" in sk:
                for i, fid in enumerate(sk["tuple"]):
                    f = self.item(fid) if fid is not None else None
                    if f and f.get("visibility") == "public":
                        self.lines.add(
                            f"struct {path} field {i}: {render_type(f['inner']['struct_field'])}"
                        )
            self.impls(path, inner["impls"])
        elif kind == "enum":
            self.lines.add(f"enum {path}{attrs}")
            for vid in inner["variants"]:
                v = self.item(vid)
                vattrs = (
                    " #[non_exhaustive]"
                    if "non_exhaustive" in v.get("attrs", [])
                    else ""
                )
                vk = v["inner"]["variant"]["kind"]
                if vk == "plain":
                    shape = ""
                elif "tuple" in vk:
                    shape = (
                        "("
                        + ", ".join(
                            render_type(self.item(f)["inner"]["struct_field"])
                            for f in vk["tuple"]
                            if f is not None
                        )
                        + ")"
                    )
                else:
                    shape = (
                        " { "
                        + ", ".join(
                            f"{self.item(f)['name']}: {render_type(self.item(f)['inner']['struct_field'])}"
                            for f in vk["struct"]["fields"]
                        )
                        + " }"
                    )
                self.lines.add(f"enum {path} variant {v['name']}{shape}{vattrs}")
            self.impls(path, inner["impls"])
        elif kind == "function":
            self.lines.add(f"{path}: {render_sig(item['name'], inner)}")
        elif kind == "constant":
            self.lines.add(f"const {path}: {render_type(inner['type'])}")
        elif kind == "static":
            self.lines.add(f"static {path}: {render_type(inner['type'])}")
        elif kind == "trait":
            self.lines.add(f"trait {path}")
            for mid in inner["items"]:
                m = self.item(mid)
                if m and "function" in m["inner"]:
                    self.lines.add(
                        f"trait {path} {render_sig(m['name'], m['inner']['function'])}"
                    )
            for iid in inner.get("implementations", []):
                imp = self.item(iid)
                if imp:
                    self.lines.add(
                        f"impl {path} for {render_type(imp['inner']['impl']['for'])}"
                    )
        elif kind == "type_alias":
            self.lines.add(f"type {path} = {render_type(inner['type'])}")
        else:
            self.lines.add(f"{kind} {path}")

    def impls(self, path: str, impl_ids):
        for iid in impl_ids:
            imp = self.item(iid)
            if imp is None:
                continue
            i = imp["inner"]["impl"]
            if i.get("blanket_impl") is not None or i.get("is_synthetic"):
                continue
            if i["trait"] is None:
                for mid in i["items"]:
                    m = self.item(mid)
                    if (
                        m
                        and m.get("visibility") == "public"
                        and "function" in m["inner"]
                    ):
                        self.lines.add(
                            f"impl {path} {render_sig(m['name'], m['inner']['function'])}"
                        )
                    elif (
                        m
                        and m.get("visibility") == "public"
                        and "constant" in m["inner"]
                    ):
                        self.lines.add(
                            f"impl {path} const {m['name']}: {render_type(m['inner']['constant']['type'])}"
                        )
            else:
                tr = i["trait"]["path"].split("::")[-1]
                if tr not in SKIPPED_TRAITS:
                    self.lines.add(
                        f"impl {path} {tr}{render_args(i['trait'].get('args'))}"
                    )


def snapshot(crate: str, features: str) -> str:
    doc = rustdoc_json(crate, features)
    w = Walker(doc)
    w.walk(doc["root"], crate.replace("-", "_"))
    return "\n".join(sorted(w.lines)) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", action="store_true", help="compare with the snapshots")
    mode.add_argument("--write", action="store_true", help="rewrite the snapshots")
    args = ap.parse_args()
    SNAPSHOTS.mkdir(parents=True, exist_ok=True)
    changed = False
    for crate, features in CRATES.items():
        now = snapshot(crate, features)
        path = SNAPSHOTS / f"{crate}.txt"
        if args.write:
            path.write_text(now)
            print(f"{path.relative_to(REPO)}: {now.count(chr(10))} items")
            continue
        before = path.read_text() if path.exists() else ""
        if now != before:
            changed = True
            sys.stdout.writelines(
                difflib.unified_diff(
                    before.splitlines(keepends=True),
                    now.splitlines(keepends=True),
                    f"{path.relative_to(REPO)} (committed)",
                    f"{crate} (this checkout)",
                )
            )
    if changed:
        print(
            "\nThe public API changed. A removed or changed line breaks users: bump the "
            "version accordingly, then `python -m gctnet_tools.public_api --write`."
        )
        return 1
    if args.check:
        print("public API: unchanged")
    return 0


if __name__ == "__main__":
    sys.exit(main())
