"""Writes protocol/vectors.json, the vector tables in protocol/SPEC.md and protocol/accelbridge.dbc.

Run `python tools/gen_protocol_artifacts.py` after a deliberate change to the wire format;
the test suite fails while the committed files differ from what this writes.
"""

from __future__ import annotations

import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from protocol.dbc import render_dbc  # noqa: E402  (after the path set-up above)
from protocol.vectors import build_vectors, render_spec_tables, render_vectors_json  # noqa: E402

BEGIN, END = "<!-- vectors:begin -->", "<!-- vectors:end -->"


def main() -> None:
    vectors = build_vectors()
    (ROOT / "protocol" / "vectors.json").write_text(render_vectors_json(vectors))
    (ROOT / "protocol" / "accelbridge.dbc").write_text(render_dbc())
    spec_path = ROOT / "protocol" / "SPEC.md"
    spec = spec_path.read_text()
    block = f"{BEGIN}\n{render_spec_tables(vectors)}{END}"
    spec, count = re.subn(re.escape(BEGIN) + ".*?" + re.escape(END), lambda _m: block, spec, flags=re.S)
    if count != 1:
        sys.exit("SPEC.md must hold exactly one vectors block")
    spec_path.write_text(spec)


if __name__ == "__main__":
    main()
