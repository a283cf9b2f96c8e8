"""Regenerate the Python code for proto/sgalign/v1/*.proto into client/sgalign/v1/.

Run `make proto` after editing a .proto file; tests/unit/test_proto_fresh.py fails when the
checked-in code is stale. The generated files are never edited by hand.
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
PROTO_ROOT = ROOT / "proto"
OUT_ROOT = ROOT / "client"
PACKAGE = pathlib.Path("sgalign") / "v1"


def generate(out_root: pathlib.Path) -> list[pathlib.Path]:
    """Generate into ``out_root``/sgalign/v1 and return the generated files, sorted."""
    from grpc_tools import protoc  # dev dependency
    import grpc_tools

    protos = sorted(str(p.relative_to(PROTO_ROOT)) for p in (PROTO_ROOT / PACKAGE).glob("*.proto"))
    include = pathlib.Path(grpc_tools.__file__).parent / "_proto"
    (out_root / PACKAGE).mkdir(parents=True, exist_ok=True)
    args = ["protoc", f"-I{PROTO_ROOT}", f"-I{include}", f"--python_out={out_root}",
            f"--pyi_out={out_root}", f"--grpc_python_out={out_root}", *protos]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed")
    for pkg in (out_root / "sgalign", out_root / PACKAGE):
        (pkg / "__init__.py").write_text('"""Generated from proto/ by scripts/gen_proto.py; never edit."""\n')
    return sorted((out_root / PACKAGE).glob("*")) + [out_root / "sgalign" / "__init__.py"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--check", action="store_true", help="exit 1 when the checked-in code is stale")
    args = ap.parse_args()
    if not args.check:
        shutil.rmtree(OUT_ROOT / PACKAGE, ignore_errors=True)
        for f in generate(OUT_ROOT):
            print(f.relative_to(ROOT))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        fresh = {p.relative_to(tmp): p.read_bytes() for p in generate(pathlib.Path(tmp)) if p.is_file()}
    current = {p.relative_to(OUT_ROOT): p.read_bytes() for p in sorted((OUT_ROOT / PACKAGE).glob("*")) if p.is_file()}
    current[pathlib.Path("sgalign/__init__.py")] = (OUT_ROOT / "sgalign" / "__init__.py").read_bytes()
    stale = sorted(str(k) for k in fresh.keys() | current.keys() if fresh.get(k) != current.get(k))
    if stale:
        print("stale generated code (run `make proto`):", *stale, sep="\n  ")
        return 1
    print("generated code is up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
