#!/usr/bin/env python3
"""Checks deploy/grafana/dashboards/*.json and deploy/prometheus/alerts.yml offline.

- every dashboard parses as JSON, has a uid, a title and panels, and every panel id is unique;
- every PromQL expression (panel targets, nested row panels, templating queries) names only
  metrics of the metric table in docs/METRICS.md (identifiers starting with `vla_attc_`,
  with the histogram suffixes _bucket/_sum/_count stripped), or `up`;
- with --promtool PATH, every dashboard expression also parses as PromQL (they are written
  into a temporary rule file, Grafana variables replaced, and `promtool check rules` runs);
- the alert rules name only those metrics too (needs PyYAML).

The metric list is read from docs/METRICS.md (its "Metric table"), the one place the names
are written down; tests/metrics.rs checks that table against a real scrape.
"""
import argparse
import json
import os
import re
import subprocess
import sys
import tempfile


def contract_metrics():
    """`{name: type}` of the rows of docs/METRICS.md's metric table."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "METRICS.md")
    text = open(path, encoding="utf-8").read()
    table = text.split("## Metric table", 1)[1].split("\n## ", 1)[0]
    out = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0].startswith("`vla_attc_"):
            out[cells[0].strip("`")] = cells[1]
    if not out:
        sys.exit(f"{path}: no metric table rows found")
    return out


CONTRACT = contract_metrics()
CONTRACT_METRICS = set(CONTRACT)
HISTOGRAMS = {n for n, t in CONTRACT.items() if t == "histogram"}
# Non-vla_attc series a query may use.
OTHER_METRICS = {"up"}

METRIC_RE = re.compile(r"(?<![A-Za-z0-9_:])vla_attc_[A-Za-z0-9_:]*")
# `up` as a series selector (not inside a word or a label value).
UP_RE = re.compile(r"(?<![A-Za-z0-9_:\"'])up(?=\s*[{\[)]|\s*$|\s*==)")


def metric_names(expr):
    """The base metric names an expression uses (histogram suffixes stripped)."""
    names = set()
    for m in METRIC_RE.findall(expr):
        base = m
        for suffix in ("_bucket", "_sum", "_count"):
            if m.endswith(suffix) and m[: -len(suffix)] in HISTOGRAMS:
                base = m[: -len(suffix)]
                break
        names.add(base)
    if UP_RE.search(expr):
        names.add("up")
    return names


def unknown_names(expr):
    return sorted(n for n in metric_names(expr) if n not in CONTRACT_METRICS | OTHER_METRICS)


def walk_panels(panels):
    for p in panels:
        yield p
        yield from walk_panels(p.get("panels", []))


def dashboard_exprs(dash):
    """(where, expr) for every PromQL expression of a dashboard."""
    out = []
    for p in walk_panels(dash.get("panels", [])):
        for t in p.get("targets", []):
            if "expr" in t:
                out.append((f"panel {p.get('id')} {p.get('title')!r} ref {t.get('refId')}", t["expr"]))
    for v in dash.get("templating", {}).get("list", []):
        if v.get("type") == "query":
            q = v.get("query")
            q = q.get("query", "") if isinstance(q, dict) else (q or "")
            out.append((f"variable ${v.get('name')}", q))
    return out


def grafana_to_promql(expr):
    """Replaces Grafana variables so promtool can parse the expression."""
    expr = expr.replace("$__rate_interval", "1m").replace("$__interval", "1m")
    expr = re.sub(r"\$\{?[A-Za-z_][A-Za-z0-9_]*\}?", ".*", expr)
    # label_values(...) is Grafana's, not PromQL: check the metric selector inside.
    m = re.fullmatch(r"\s*label_values\(\s*([^,]+?)\s*(,\s*[A-Za-z_][A-Za-z0-9_]*\s*)?\)\s*", expr)
    return m.group(1) if m else expr


def check_dashboard(path, promtool):
    errors = []
    with open(path, encoding="utf-8") as f:
        dash = json.load(f)
    for key in ("uid", "title", "panels"):
        if not dash.get(key):
            errors.append(f"{path}: no {key}")
    ids = [p.get("id") for p in walk_panels(dash.get("panels", []))]
    dup = sorted({i for i in ids if ids.count(i) > 1}, key=str)
    if dup:
        errors.append(f"{path}: duplicate panel ids {dup}")
    exprs = dashboard_exprs(dash)
    if not exprs:
        errors.append(f"{path}: no PromQL expressions")
    used = set()
    for where, expr in exprs:
        names = metric_names(expr)
        used |= names
        if not names:
            errors.append(f"{path}: {where}: names no metric: {expr}")
        for n in unknown_names(expr):
            errors.append(f"{path}: {where}: `{n}` is not in docs/METRICS.md")
    if promtool:
        rules = {"groups": [{"name": "dashboard", "rules": [
            {"record": f"dashboard:expr_{i}", "expr": grafana_to_promql(e)}
            for i, (_, e) in enumerate(exprs)]}]}
        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as tmp:
            json.dump(rules, tmp)  # JSON is YAML
        try:
            r = subprocess.run([promtool, "check", "rules", tmp.name], capture_output=True, text=True)
        finally:
            os.unlink(tmp.name)
        if r.returncode != 0:
            errors.append(f"{path}: promtool cannot parse its expressions:\n{r.stdout}{r.stderr}")
        else:
            print(f"{path}: promtool parsed all {len(exprs)} expressions")
    print(f"{path}: {len(ids)} panels, {len(exprs)} expressions, metrics: {', '.join(sorted(used))}")
    missing = sorted(CONTRACT_METRICS - used)
    if missing:
        print(f"{path}: (not shown: {', '.join(missing)})")
    return errors


def check_alerts(path):
    try:
        import yaml
    except ImportError:
        print(f"{path}: PyYAML missing, alert metric names not checked")
        return []
    errors = []
    with open(path, encoding="utf-8") as f:
        doc = yaml.safe_load(f)
    n = 0
    for g in doc.get("groups", []):
        for r in g.get("rules", []):
            n += 1
            name = r.get("alert") or r.get("record")
            expr = str(r.get("expr", ""))
            if not metric_names(expr):
                errors.append(f"{path}: {name}: names no metric")
            for u in unknown_names(expr):
                errors.append(f"{path}: {name}: `{u}` is not in docs/METRICS.md")
    print(f"{path}: {n} rules, metric names all in docs/METRICS.md" if not errors else f"{path}: {n} rules")
    return errors


def main():
    here = os.path.relpath(os.path.dirname(os.path.abspath(__file__)))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dashboards", nargs="*",
                    default=[os.path.join(here, "grafana", "dashboards", "vla-attc.json")])
    ap.add_argument("--alerts", default=os.path.join(here, "prometheus", "alerts.yml"))
    ap.add_argument("--promtool", help="promtool binary: also parse every expression")
    args = ap.parse_args()
    errors = []
    for d in args.dashboards:
        errors += check_dashboard(d, args.promtool)
    if args.alerts:
        errors += check_alerts(args.alerts)
    for e in errors:
        print(f"ERROR {e}", file=sys.stderr)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
