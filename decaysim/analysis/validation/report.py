"""``run_all``: every validation metric and the forensic timing table -> report.md + report.json."""

from __future__ import annotations

import json
import time
from pathlib import Path

from decaysim.analysis.validation import forensic, livor, mummification, weathering


def run_all(out_dir, scenario_dir=None) -> dict:
    """Run the whole suite on the ``test`` presets and write ``report.md`` and ``report.json``.

    Args:
        out_dir: folder for the report and its pictures (created).
        scenario_dir: folder with the scenario TOMLs (default: the repository's ``validation/``).

    Returns:
        ``{"claims": [...], "forensic_table": [...], "passed": int, "failed": int,
        "seconds": float}``; each claim as :func:`~decaysim.analysis.validation.common.claim`.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    livor_run = livor.experiment(scenario_dir)
    timing_claims, table = forensic.timing_table(
        livor_run, out, cold=livor.experiment(scenario_dir, "livor_cold")
    )
    claims = [*livor.metrics(livor_run, out), *timing_claims]
    drying = mummification.experiment(scenario_dir)
    claims += [
        mummification.fingers_dry_first(drying, out),
        mummification.volume_follows_moisture(drying, out),
        *mummification.skin_wrinkles(drying, out),
        mummification.bones_fixed(drying, out),
        *mummification.shading(drying, out),
    ]
    claims += weathering.metrics(scenario_dir, out)
    for c in claims:
        if c["picture"] is not None and not (out / c["picture"]).exists():
            c["picture"] = None
    passed = sum(c["passed"] for c in claims)
    result = {
        "claims": claims,
        "forensic_table": table,
        "passed": passed,
        "failed": len(claims) - passed,
        "failures": [c["name"] for c in claims if not c["passed"]],
        "seconds": time.perf_counter() - start,
    }
    (out / "report.json").write_text(json.dumps(result, indent=2, default=_plain))
    (out / "report.md").write_text(markdown(result))
    return result


def _plain(value):
    """JSON form of numpy scalars and arrays."""
    return value.tolist() if hasattr(value, "tolist") else str(value)


def _number(value: float) -> str:
    return f"{value:.4g}"


def markdown(result: dict) -> str:
    """The report as Markdown: claims table, forensic table, pictures (relative paths)."""
    mechanism = [c for c in result["claims"] if c.get("kind", "claim") == "claim"]
    invariants = [c for c in result["claims"] if c.get("kind") == "invariant"]
    failures = result.get("failures", [c["name"] for c in result["claims"] if not c["passed"]])
    lines = [
        "# decaysim validation report",
        "",
        f"{sum(c['passed'] for c in mechanism)} of {len(mechanism)} claims and "
        f"{sum(c['passed'] for c in invariants)} of {len(invariants)} invariants pass "
        f"({result['seconds']:.0f} s on the `test` presets). Thresholds are fixed in advance "
        "from the thesis' wording (F17 = Frerichs 2017) or the forensic literature; "
        "colour differences are CIEDE2000 of the skin model's albedo (1 = just noticeable). "
        "A claim with a control run passes only if the control run (mechanism switched off) "
        "fails the same threshold.",
        "",
        "Failures: " + (", ".join(f"`{name}`" for name in failures) if failures else "none"),
        "",
        "## Claims",
        "",
        "| claim | value | threshold | control run | units | result |",
        "|---|---|---|---|---|---|",
    ]
    for c in mechanism:
        mark = "pass" if c["passed"] else "**FAIL**"
        text = c["claim"].replace("|", "/")
        control = (
            f"{_number(c['control'])} ({c['control_run']})" if c.get("control") is not None else "-"
        )
        lines.append(
            f"| `{c['name']}`: {text} | {_number(c['value'])} | {c['threshold']} | {control} | "
            f"{c['units']} | {mark} |"
        )
    lines += [
        "",
        "## Invariants (true by construction; they check the implementation)",
        "",
        "| invariant | value | threshold | units | result |",
        "|---|---|---|---|---|",
    ]
    for c in invariants:
        mark = "pass" if c["passed"] else "**FAIL**"
        lines.append(
            f"| `{c['name']}`: {c['claim'].replace('|', '/')} | {_number(c['value'])} | "
            f"{c['threshold']} | {c['units']} | {mark} |"
        )
    lines += [
        "",
        "## Forensic timing table (default livor parameters)",
        "",
        "| quantity | simulated [h] | forensic range [h] | inside | source |",
        "|---|---|---|---|---|",
    ]
    for row in result["forensic_table"]:
        low, high = row["range_h"]
        inside = "yes" if row["inside"] else "**no**"
        lines.append(
            f"| {row['quantity']} | {_number(row['simulated_h'])} | {low:.3g}-{high:.3g} | "
            f"{inside} | {row['source']} |"
        )
    pictures = list(dict.fromkeys(c["picture"] for c in result["claims"] if c["picture"]))
    lines += ["", "## Pictures", ""]
    for picture in pictures:
        users = ", ".join(f"`{c['name']}`" for c in result["claims"] if c["picture"] == picture)
        lines += [f"![{picture}]({picture})", "", f"*{users}*", ""]
    lines += ["## Details", ""]
    for c in result["claims"]:
        if c["details"]:
            numbers = ", ".join(
                f"{k} = {_number(v) if isinstance(v, float) else v}"
                for k, v in c["details"].items()
            )
            lines.append(f"- `{c['name']}`: {numbers}")
    return "\n".join(lines) + "\n"
