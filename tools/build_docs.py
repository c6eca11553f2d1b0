"""Build the HTML API reference of the library ``jaxmg`` with pdoc.

    python tools/build_docs.py [--out docs/api]

Writes one page per module of ``jaxmg`` (``docs/api/index.html`` first; the folder is ignored by git) and exits
1 if any module fails to import, naming it: pdoc imports every module it documents, so a module whose import
fails would otherwise be left out with only a warning. Needs ``pdoc`` (``pip install pdoc``).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# pdoc's warnings that mean a module was not documented at all.
IMPORT_FAILURES = ("Error importing", "Error loading", "Cannot find spec")


def build(out: Path) -> list[str]:
    """Render ``jaxmg`` into ``out`` (emptied first); returns the import failures pdoc reported."""
    import pdoc
    import pdoc.render

    sys.path.insert(0, str(ROOT))  # the checkout's jaxmg, installed or not
    pdoc.render.configure(docformat="restructuredtext", footer_text="jaxmg")
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            pdoc.pdoc("jaxmg", output_directory=out)
        except RuntimeError as error:  # the top-level package itself does not import
            return [f"{error}: {error.__cause__!r}"]
    failures = [str(w.message) for w in caught if str(w.message).startswith(IMPORT_FAILURES)]
    # Other warnings (an annotation of a third-party type pdoc cannot resolve) leave the page in place: one line
    # per kind.
    others = Counter(str(w.message).split(" for ")[0] for w in caught if not str(w.message).startswith(IMPORT_FAILURES))
    for message, count in others.items():
        print(f"warning: {message.splitlines()[0]} ({count}x)", file=sys.stderr)
    return failures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Build the HTML API reference of jaxmg with pdoc.")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "api", help="output folder (default docs/api/)")
    args = parser.parse_args(argv)
    try:
        import pdoc  # noqa: F401
    except ImportError:
        print("error: pdoc is not installed (pip install pdoc)", file=sys.stderr)
        return 2
    start = time.perf_counter()
    failures = build(args.out)
    for failure in failures:
        lines = failure.splitlines()
        print(f"error: {lines[0]}", file=sys.stderr)
        if len(lines) > 1:  # the end of the traceback: where the import failed
            print("\n".join(lines[-3:]), file=sys.stderr)
    if failures:
        return 1
    pages = sum(1 for _ in args.out.rglob("*.html"))
    print(f"{pages} pages in {args.out} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
