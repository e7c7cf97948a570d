"""Tables in ``docs/`` written from the JSON of a benchmark script, never typed by hand.

A page's generated region lies between two marker lines::

    <!-- SCRIPT: NAME -->
    ...
    <!-- /SCRIPT -->

where SCRIPT is the script's name without ``.py`` (``bench_engine``) and NAME the table's key
in the script's JSON (``first_step``). :func:`rewrite` replaces what lies between them by a
comment naming the JSON, the command that measured it, its XLA_FLAGS, jax version and cores,
and the table. A script measures with ``--json FILE`` (:func:`meta` + :func:`write_json`) and
rewrites its page from that file with ``--report FILE`` (:func:`report`), without running
anything; the table itself comes from one function that the live print uses too.

The benchmarks directory is on ``sys.path`` when a script in it runs: ``import docs_tables``.
A study in ``benchmarks/studies/`` puts it there itself and passes ``folder="studies"``: its
commands name ``benchmarks/studies/SCRIPT.py`` while its regions keep the key ``SCRIPT``.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
from collections.abc import Callable, Mapping

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
DOCS = os.path.join(ROOT, "docs")


def script_path(script: str, folder: str = "") -> str:
    """``benchmarks/SCRIPT.py``, or ``benchmarks/FOLDER/SCRIPT.py`` for a script in a folder
    of benchmarks/ (``folder="studies"``)."""
    return "/".join(["benchmarks", *([folder] if folder else []), f"{script}.py"])


def meta(script: str, argv: list[str] | None = None, *, folder: str = "", **args) -> dict:
    """What a JSON records besides its figures: the command (``python benchmarks/SCRIPT.py``,
    or ``benchmarks/FOLDER/SCRIPT.py``, and its arguments), the parsed arguments ``args``,
    XLA_FLAGS, jax version, cores, devices."""
    import jax

    argv = sys.argv[1:] if argv is None else list(argv)
    args = {k: v for k, v in args.items() if k not in ("report", "page")}  # not the figures'
    return dict(
        command=shlex.join(["python", script_path(script, folder), *argv]),  # as a shell reads it
        args=args,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        jax_version=jax.__version__,
        cores=len(os.sched_getaffinity(0)),
        devices=[str(d) for d in jax.devices()],
    )


def add_arguments(ap, page: str) -> None:
    """A script's ``--json FILE`` (also write the figures there), ``--report FILE`` (rewrite
    the page's tables from that JSON, running nothing) and ``--page`` (default ``page``)."""
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the figures here")
    ap.add_argument(
        "--report", default=None, metavar="FILE", help="rewrite the page's tables from this JSON"
    )
    ap.add_argument("--page", default=page, help="the page --report rewrites")


def markdown_table(caption: str, columns: list[str], rows) -> str:
    """``caption``, a blank line and a table of ``columns`` with ``rows`` (lists of cells)."""
    lines = [caption, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def report_or_measure(
    script: str, a, argv, render: Mapping[str, Callable], measure, folder: str = ""
) -> None:
    """The end of a one-table script's ``main``, after parsing into ``a``: with ``--report``,
    rewrite the page from that JSON and run nothing; else ``measure(a)``, print its table
    (``render``'s one entry) and, with ``--json``, write it under the table's name with
    :func:`meta`. ``folder``: that of the script under benchmarks/ (:func:`script_path`)."""
    if a.report:
        report(a.report, a.page, script, render, folder)
        return
    ((name, table),) = render.items()
    entry = measure(a)
    print(table(entry), flush=True)
    if a.json:
        write_json(a.json, dict(meta(script, argv, folder=folder, **vars(a)), **{name: entry}))


def write_json(path: str, data) -> None:
    """Write ``data`` as JSON whole: to a temporary file beside ``path``, renamed over it."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)
    print(f"wrote {path}", file=sys.stderr)


def _rel(path: str) -> str:
    """``path`` relative to the repository root (as the pages name files)."""
    return os.path.relpath(os.path.abspath(path), ROOT)


def rewrite(
    page: str,
    script: str,
    name: str,
    markdown: str,
    source_json: str,
    command: str | None,
    xla_flags: str | None,
    jax_version: str | None,
    cores: int | None = None,
    folder: str = "",
) -> None:
    """Replace the region ``<!-- SCRIPT: NAME -->`` … ``<!-- /SCRIPT -->`` of ``page`` by a
    comment saying where the table comes from, and ``markdown``, indented as the head marker
    is (a region in a list item). The page is written whole (a temporary file renamed over
    it). A page without the region is an error. ``folder``: that of the script under
    benchmarks/ (:func:`script_path`); a ``command`` recorded before the script moved there
    is named with its path now."""
    with open(page) as f:
        text = f.read()
    head, end = f"<!-- {script}: {name} -->", f"<!-- /{script} -->"
    if head not in text:
        raise ValueError(f"{_rel(page)} has no region {head}")
    a = text.index(head) + len(head)
    b = text.index(end, a)
    src = _rel(source_json)
    path = script_path(script, folder)
    how = [f"from {src} by `python {path} --report {src}`"]
    old = f"python {script_path(script)}"
    if command and folder and (command == old or command.startswith(old + " ")):
        command = f"python {path}" + command[len(old) :]
    if command:
        how.append(f"measured by `{command}`")
    # None: a JSON written before the flags were recorded; "": the flags were not set.
    how.append("XLA_FLAGS: " + ("not recorded" if xla_flags is None else xla_flags or "default"))
    on = f"jax {jax_version or 'unknown'}"
    if cores is not None:
        on += f", {cores} cores"
    how.append(on)
    # A region inside a list item keeps the item's indentation (that of its head marker).
    start = text.rindex("\n", 0, a - len(head)) + 1 if "\n" in text[: a - len(head)] else 0
    indent = text[start : a - len(head)]
    lines = [f"<!-- {'; '.join(how)} -->", *markdown.strip().splitlines()]
    body = "".join(f"\n{indent}{line}" for line in lines) + f"\n{indent}"
    write_text(page, text[:a] + body + text[b:])


def write_text(path: str, text: str) -> None:
    """Write ``text`` whole (a temporary file renamed over ``path``)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def report(
    source_json: str,
    page: str,
    script: str,
    render: Mapping[str, Callable[[object], str]],
    folder: str = "",
) -> list[str]:
    """Rewrite each region of ``page`` whose table the JSON holds: ``render[NAME]`` turns the
    JSON's ``NAME`` entry into markdown. Returns the names rewritten; an error when none.
    ``folder``: that of the script under benchmarks/ (:func:`script_path`)."""
    with open(source_json) as f:
        data = json.load(f)
    done = []
    for name, fn in render.items():
        if name not in data:
            continue
        entry = data[name]
        # An entry measured in a child process with flags of its own carries them.
        own = entry.get("xla_flags") if isinstance(entry, dict) else None
        rewrite(
            page,
            script,
            name,
            fn(entry),
            source_json,
            data.get("command"),
            own if own is not None else data.get("xla_flags"),
            data.get("jax_version"),
            data.get("cores"),
            folder,
        )
        done.append(name)
    if not done:
        raise SystemExit(f"{source_json} holds none of the tables {', '.join(render)}")
    print(f"{_rel(page)}: rewrote {', '.join(done)} from {_rel(source_json)}", file=sys.stderr)
    return done
