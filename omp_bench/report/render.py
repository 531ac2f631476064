"""One renderer for a plain table (headers, rows of text, a caption) in Markdown, LaTeX (booktabs) or CSV, so every
table of the report comes in all three formats, and one place that turns Markdown-flavoured text into LaTeX."""
from __future__ import annotations

import csv
import io
import re

from omp_bench.core.errors import unknown

FORMATS = ("markdown", "latex", "csv")
_CODE = re.compile(r"`([^`]*)`")
_SPECIAL = {"\\": "\\textbackslash{}", "&": "\\&", "%": "\\%", "#": "\\#", "_": "\\_", "{": "\\{",
            "}": "\\}", "~": "\\textasciitilde{}", "^": "\\textasciicircum{}"}


def latex_escape(s: str) -> str:
    """Plain or lightly marked-up text -> LaTeX: `code` becomes \\texttt{code}, **bold** \\textbf{bold}, and the
    special characters are escaped (text that already holds LaTeX markup keeps it)."""
    if "\\textbf" in s or "$" in s:
        return s.replace("±", "$\\pm$").replace("†", "$^\\dagger$").replace("%", "\\%")
    s = "".join(_SPECIAL.get(ch, ch) for ch in s)
    s = _CODE.sub(lambda m: f"\\texttt{{{m.group(1)}}}", s)
    s = re.sub(r"\*\*([^*]+)\*\*", r"\\textbf{\1}", s)
    return (s.replace("±", "$\\pm$").replace("†", "$^\\dagger$").replace("≥", "$\\geq$").replace("≤", "$\\leq$")
            .replace("×", "$\\times$").replace(" > ", " $>$ ").replace("<", "$<$"))


def table_text(headers: list[str], rows: list[list[str]], fmt: str, caption: str = "",
               align: str | None = None) -> str:
    """A table in one of FORMATS; CSV carries no caption (a reader of CSV wants the cells only)."""
    if fmt == "markdown":
        lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines) + ("\n\n" + caption if caption else "") + "\n"
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(headers)
        w.writerows(rows)
        return buf.getvalue()
    if fmt == "latex":
        spec = align or ("l" + "c" * (len(headers) - 1))
        lines = ["\\begin{table}[ht]", "\\centering", "\\scriptsize", f"\\begin{{tabular}}{{@{{}}{spec}@{{}}}}",
                 "\\toprule", " & ".join(latex_escape(h) for h in headers) + " \\\\", "\\midrule"]
        lines += [" & ".join(latex_escape(x) for x in r) + " \\\\" for r in rows]
        lines += ["\\bottomrule", "\\end{tabular}"]
        if caption:
            lines.append(f"\\caption{{{latex_escape(caption)}}}")
        lines.append("\\end{table}")
        return "\n".join(lines) + "\n"
    raise unknown("format", fmt, FORMATS)
