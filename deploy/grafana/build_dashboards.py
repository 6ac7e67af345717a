"""Writes the Grafana dashboards in deploy/grafana/dashboards/ from one description.

    python deploy/grafana/build_dashboards.py          # rewrite the JSON files
    python deploy/grafana/build_dashboards.py --check  # exit 1 if they are out of date

The JSON files are what Grafana provisions; this script keeps their panels, variables and
datasource references consistent (tests compare the files with its output and every query
with the metric names the code exports).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys

HERE = Path(__file__).resolve().parent
OUT = HERE / "dashboards"
DATASOURCE = {"type": "prometheus", "uid": "decadqn-prometheus"}  # provisioning/datasources/prometheus.yaml
SEL = 'run=~"$run", algorithm=~"$algorithm", environment=~"$environment"'
RUN = "run, algorithm, environment, seed"  # one series per run, whatever processes export it



def latency_quantile(q: float, kind: str) -> str:
    """The q-quantile of the replay's insert or sample latency, per run and table."""
    return (f"histogram_quantile({q}, sum by (run, table, le) ("
            f"rate(decadqn_replay_{kind}_latency_seconds_bucket{{{SEL}}}[$__rate_interval])))")

def variables(source_metric: str) -> dict:
    """environment -> algorithm -> run, each narrowed by the ones before it."""
    def var(name: str, selector: str) -> dict:
        q = f"label_values({source_metric}{selector}, {name})"
        return {
            "name": name, "label": name, "type": "query", "datasource": DATASOURCE,
            "query": {"query": q, "refId": f"var-{name}", "qryType": 1}, "definition": q,
            "refresh": 2, "includeAll": True, "multi": True, "allValue": ".*", "sort": 1,
            "current": {"selected": True, "text": ["All"], "value": ["$__all"]}, "options": [],
            "hide": 0, "regex": "", "skipUrlSync": False,
        }
    return {"list": [
        var("environment", ""),
        var("algorithm", '{environment=~"$environment"}'),
        var("run", '{environment=~"$environment", algorithm=~"$algorithm"}'),
    ]}


class Layout:
    """Panels two to a row of the grid, with collapsible section rows."""

    def __init__(self):
        self.panels: list[dict] = []
        self.y = 0
        self.x = 0
        self.next_id = 1

    def _id(self) -> int:
        self.next_id += 1
        return self.next_id - 1

    def section(self, title: str) -> None:
        if self.x:
            self.y += 8
            self.x = 0
        self.panels.append({"type": "row", "title": title, "collapsed": False, "id": self._id(), "panels": [],
                            "gridPos": {"h": 1, "w": 24, "x": 0, "y": self.y}})
        self.y += 1

    def timeseries(self, title: str, description: str, targets: list[tuple[str, str]], unit: str = "short",
                   width: int = 12, **defaults) -> None:
        self._place(width, {
            "type": "timeseries", "title": title, "description": description, "datasource": DATASOURCE,
            "fieldConfig": {"defaults": {"unit": unit, **defaults, "custom": {"lineWidth": 1, "fillOpacity": 0,
                                                                              "showPoints": "auto"}},
                            "overrides": []},
            "options": {"legend": {"displayMode": "list", "placement": "bottom", "showLegend": True},
                        "tooltip": {"mode": "multi", "sort": "desc"}},
            "targets": [{"refId": chr(ord("A") + i), "datasource": DATASOURCE, "expr": expr,
                         "legendFormat": legend, "range": True, "instant": False}
                        for i, (expr, legend) in enumerate(targets)],
        })

    def table(self, title: str, description: str, columns: list[tuple[str, str]], width: int = 24) -> None:
        refs = [chr(ord("A") + i) for i in range(len(columns))]
        rename = {f"Value #{r}": name for r, (_, name) in zip(refs, columns)}
        self._place(width, {
            "type": "table", "title": title, "description": description, "datasource": DATASOURCE,
            "fieldConfig": {"defaults": {"unit": "short", "decimals": 3}, "overrides": []},
            "options": {"showHeader": True, "cellHeight": "sm"},
            "targets": [{"refId": r, "datasource": DATASOURCE, "expr": expr, "format": "table",
                         "instant": True, "range": False} for r, (expr, _) in zip(refs, columns)],
            "transformations": [
                {"id": "merge", "options": {}},
                {"id": "organize", "options": {"excludeByName": {"Time": True}, "renameByName": rename}},
            ],
        })

    def xy(self, title: str, description: str, x: tuple[str, str], y: tuple[str, str], by: str,
           y_unit: str = "short", width: int = 12, **y_defaults) -> None:
        """Points (x, y) of two instant-in-time series joined on time, one series per value of
        label `by`: e.g. greedy test return against the env steps it was tested at. Both queries
        come back as tables; `merge` joins them on (Time, labels), `partitionByValues` splits
        the rows into one frame per `by` value, and the xychart draws each frame's x column
        against its y column."""
        (x_expr, x_name), (y_expr, y_name) = x, y
        self._place(width, {
            "type": "xychart", "title": title, "description": description, "datasource": DATASOURCE,
            "fieldConfig": {"defaults": {"unit": y_unit, **y_defaults,
                                         "custom": {"show": "points+lines", "pointSize": {"fixed": 5},
                                                    "lineWidth": 1, "axisPlacement": "auto"}},
                            "overrides": [{"matcher": {"id": "byName", "options": x_name},
                                           "properties": [{"id": "unit", "value": "short"},
                                                          {"id": "custom.axisLabel", "value": x_name}]}]},
            "options": {
                "mapping": "auto",
                "series": [{"x": {"matcher": {"id": "byName", "options": x_name}},
                            "y": {"matcher": {"id": "byName", "options": y_name}}}],
                "legend": {"displayMode": "list", "placement": "bottom", "showLegend": True},
                "tooltip": {"mode": "single"},
            },
            "targets": [{"refId": ref, "datasource": DATASOURCE, "expr": expr, "format": "table",
                         "range": True, "instant": False}
                        for ref, expr in (("A", x_expr), ("B", y_expr))],
            "transformations": [
                {"id": "merge", "options": {}},
                {"id": "organize", "options": {
                    "renameByName": {"Value #A": x_name, "Value #B": y_name},
                    "indexByName": {by: 0, x_name: 1, y_name: 2}}},
                # asLabels: each frame's fields carry {by: value}, so the legend names the algorithm.
                {"id": "partitionByValues", "options": {"fields": [by], "keepFields": False,
                                                        "naming": {"asLabels": True}}},
            ],
        })

    def _place(self, width: int, panel: dict) -> None:
        if self.x + width > 24:
            self.y += 8
            self.x = 0
        panel["id"] = self._id()
        panel["gridPos"] = {"h": 8, "w": width, "x": self.x, "y": self.y}
        self.panels.append(panel)
        self.x += width
        if self.x >= 24:
            self.y += 8
            self.x = 0


def per_run(metric: str) -> str:
    return f"max by ({RUN}) ({metric}{{{SEL}}})"


def by_algorithm(metric: str) -> str:
    # The mean over the selected seeds/runs of each algorithm, as the paper's curves.
    return f"avg by (environment, algorithm) (max by ({RUN}) ({metric}{{{SEL}}}))"


def per_run_rate(counter: str) -> str:
    return f"sum by ({RUN}) (rate({counter}{{{SEL}}}[$__rate_interval]))"


def per_run_total(counter: str) -> str:
    # A counter's parts: the actors' env steps of a distributed run, or the one fused process.
    return f"sum by ({RUN}) ({counter}{{{SEL}}})"


def training() -> dict:
    L = Layout()
    L.section("Learning curves")
    L.xy("Greedy test return vs env steps, by algorithm",
         "Each point: a greedy decentralized test (OvercookedV2: the sparse delivery return), at the env "
         "steps it ran; the mean over the selected runs (seeds) of each algorithm. Pick one environment. "
         "Mean ± s.e. over seeds as the paper plots them: `decadqn report`.",
         (by_algorithm("decadqn_test_env_steps"), "env steps"), (by_algorithm("decadqn_test_return"), "test return"),
         by="algorithm")
    L.xy("Greedy test win rate vs env steps, by algorithm (SMAX)",
         "Each point: a greedy test's win rate at the env steps it ran; mean over the selected runs.",
         (by_algorithm("decadqn_test_env_steps"), "env steps"), (by_algorithm("decadqn_test_win_rate"), "win rate"),
         by="algorithm", y_unit="percentunit", min=0, max=1)
    L.timeseries("Greedy test return by algorithm (wall time)",
                 "Mean over the selected runs (seeds) of the latest greedy decentralized test return, "
                 "against wall time.",
                 [(by_algorithm("decadqn_test_return"), "{{environment}} {{algorithm}}")])
    L.timeseries("Greedy test win rate by algorithm (SMAX)",
                 "Mean over the selected runs of the latest greedy test win rate.",
                 [(by_algorithm("decadqn_test_win_rate"), "{{environment}} {{algorithm}}")],
                 unit="percentunit", min=0, max=1)
    L.timeseries("Training return", "Mean episodic return of the training (epsilon-greedy) episodes.",
                 [(per_run("decadqn_train_return"), "{{run}}"),
                  (per_run("decadqn_train_shaped_return"), "{{run}} shaped")])
    L.timeseries("Training win rate (SMAX)", "Fraction of training episodes won.",
                 [(per_run("decadqn_train_win_rate"), "{{run}}")], unit="percentunit", min=0, max=1)
    L.timeseries("Environment steps", "Environment steps taken by each run (all its actors).",
                 [(per_run_total("decadqn_env_steps_total"), "{{run}}")])
    L.timeseries("Greedy test return by run", "Latest greedy test return of each run.",
                 [(per_run("decadqn_test_return"), "{{run}}")])
    L.table("Runs: latest values", "One row per run: where it is and how well its latest greedy test did.",
            [(per_run_total("decadqn_env_steps_total"), "env steps"),
             (per_run("decadqn_test_env_steps"), "tested at env steps"),
             (per_run("decadqn_test_return"), "test return"),
             (per_run("decadqn_test_win_rate"), "test win rate"),
             (per_run_total("decadqn_learner_updates_total"), "updates")])
    L.section("Losses and projection")
    L.timeseries("L_U (critic U / team TD loss)", "Dec-ADQN: the TD loss of the centralized critic U. "
                 "Baselines: their TD loss on the team value.",
                 [(per_run("decadqn_loss_u"), "{{run}}")])
    L.timeseries("L_Q of the agents", "Per-agent regression losses toward the shared target y: mean and "
                 "worst agent (per-agent values are in the run's curves.jsonl).",
                 [(per_run("decadqn_loss_q"), "{{run}} mean"), (per_run("decadqn_loss_q_max"), "{{run}} max")])
    L.timeseries("Projection residual", "Mean squared residual (y - Q_i)^2 of the agents: at the projection, the "
                 "conditional variance of y given agent i's history. Mean over agents and worst agent.",
                 [(per_run("decadqn_projection_residual"), "{{run}} mean"),
                  (per_run("decadqn_projection_residual_max"), "{{run}} max")])
    L.timeseries("Total loss and gradient norm", "The loss the update minimizes; gradient norm before clipping.",
                 [(per_run("decadqn_loss"), "{{run}} loss"), (per_run("decadqn_grad_norm"), "{{run}} grad norm")])
    L.timeseries("Q values and targets", "Mean Q of the taken actions and mean TD target y.",
                 [(per_run("decadqn_q_mean"), "{{run}} Q"), (per_run("decadqn_target_mean"), "{{run}} y")])
    L.timeseries("Exploration epsilon", "Epsilon of the acting policy.",
                 [(per_run("decadqn_epsilon"), "{{run}}")], min=0, max=1)
    L.section("Throughput and parameters")
    L.timeseries("Environment steps per second", "Measured by the run over each log interval, and the rate of "
                 "its env-step counter.",
                 [(per_run("decadqn_env_steps_per_second"), "{{run}} measured"),
                  (per_run_rate("decadqn_env_steps_total"), "{{run}} rate")])
    L.timeseries("Learner updates per second", "Gradient steps per second.",
                 [(per_run_rate("decadqn_learner_updates_total"), "{{run}}")])
    L.timeseries("Parameter version", "Latest parameter version of each run (fused mode: its gradient steps).",
                 [(per_run("decadqn_param_version"), "{{run}}")])
    L.timeseries("Parameter staleness", "Versions the acting parameters lag the learner's latest (0 in "
                 "fused mode), and the age in updates of the sequences the learner sampled.",
                 [(per_run("decadqn_param_staleness_versions"), "{{run}} acting lag"),
                  (per_run("decadqn_learner_sample_age_updates"), "{{run}} sample age")])
    L.timeseries("Learner waiting for data", "Seconds per second the learner waited for sampled batches "
                 "(replay's rate limiter or slow actors); 0 in fused mode, where acting and learning alternate.",
                 [(per_run_rate("decadqn_learner_data_wait_seconds_total"), "{{run}}")], unit="percentunit",
                 min=0, max=1)
    return dashboard("decadqn-training", "decadqn: training", L, "decadqn_env_steps_total")


def replay() -> dict:
    L = Layout()
    r = "run, algorithm, environment, seed, table"
    L.section("Replay")
    L.timeseries("Replay fill", "Stored sequences over capacity.",
                 [(f"max by ({r}) (decadqn_replay_size{{{SEL}}}) / max by ({r}) (decadqn_replay_max_size{{{SEL}}})",
                   "{{run}} {{table}}")], unit="percentunit", min=0, max=1)
    L.timeseries("Replay size", "Stored sequences.", [(f"max by ({r}) (decadqn_replay_size{{{SEL}}})",
                                                       "{{run}} {{table}}")])
    L.timeseries("Inserts per second", "Sequences inserted per second.",
                 [(f"sum by ({r}) (rate(decadqn_replay_inserted_sequences_total{{{SEL}}}[$__rate_interval]))",
                   "{{run}} {{table}}")])
    L.timeseries("Samples per second", "Sequences sampled per second.",
                 [(f"sum by ({r}) (rate(decadqn_replay_sampled_sequences_total{{{SEL}}}[$__rate_interval]))",
                   "{{run}} {{table}}")])
    L.timeseries("Replay bytes per second", "Payload bytes inserted and sampled per second.",
                 [(f"sum by ({r}) (rate(decadqn_replay_inserted_bytes_total{{{SEL}}}[$__rate_interval]))",
                   "{{run}} inserted"),
                  (f"sum by ({r}) (rate(decadqn_replay_sampled_bytes_total{{{SEL}}}[$__rate_interval]))",
                   "{{run}} sampled")], unit="Bps")
    L.section("Rate limiter")
    L.timeseries("Rate limiter blocking", "Seconds per second that callers waited for the rate limiter: "
                 "inserts (actors too far ahead) and samples (learner too far ahead).",
                 [(f"sum by (run, table, op) (rate(decadqn_replay_rate_limiter_blocked_seconds_total{{{SEL}}}"
                   f"[$__rate_interval]))", "{{run}} {{op}}")], unit="percentunit")
    L.timeseries("Rate limiter cursor", "inserts * samples_per_insert - samples; the limiter keeps it in a band.",
                 [(f"max by ({r}) (decadqn_replay_rate_limiter_cursor{{{SEL}}})", "{{run}} {{table}}")])
    L.timeseries("Insert and sample latency (p50, p99)", "Per request, rate-limiter wait included.",
                 [(latency_quantile(q, kind), f"{{{{run}}}} {kind} p{int(q * 100)}")
                  for kind in ("insert", "sample") for q in (0.5, 0.99)], unit="s")
    L.timeseries("Time since the last replay checkpoint", "Age of the newest checkpoint of each table.",
                 [(f"time() - max by ({r}) (decadqn_replay_last_checkpoint_timestamp_seconds{{{SEL}}})",
                   "{{run}} {{table}}")], unit="s")
    return dashboard("decadqn-replay", "decadqn: replay", L, "decadqn_replay_size")


def dashboard(uid: str, title: str, layout: Layout, source_metric: str) -> dict:
    return {
        "uid": uid, "title": title, "tags": ["decadqn"], "timezone": "browser", "editable": True,
        "schemaVersion": 39, "version": 1, "refresh": "10s", "graphTooltip": 1,
        "time": {"from": "now-1h", "to": "now"},
        "annotations": {"list": []},
        "templating": variables(source_metric),
        "links": [{"title": "decadqn dashboards", "type": "dashboards", "tags": ["decadqn"], "asDropdown": True}],
        "panels": layout.panels,
    }


DASHBOARDS = {"decadqn-training.json": training, "decadqn-replay.json": replay}


def render() -> dict[str, str]:
    return {name: json.dumps(build(), indent=2) + "\n" for name, build in DASHBOARDS.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 when a file differs")
    args = ap.parse_args(argv)
    stale = []
    for name, text in render().items():
        path = OUT / name
        if path.exists() and path.read_text() == text:
            continue
        stale.append(name)
        if not args.check:
            OUT.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    if args.check and stale:
        print(f"out of date: {stale}; run python deploy/grafana/build_dashboards.py", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
