"""Scenario loading: defaults, shipped files, and one-line errors naming the key."""

import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from common.assembly import copilot_deadmen, copilot_operators, master_deadmen, master_operators, task_path
from common.operators import ReplayOperator, SyntheticOperator, write_csv
from common.scenario import (
    DEFAULT_TREMOR_M,
    ScenarioError,
    load_scenario,
    scenario_from_dict,
    scenario_warnings,
)
from common.signals import SignalLog
from master_station.config import MasterConfig
from master_station.station import MasterStation

ROOT = Path(__file__).resolve().parent.parent


def doc_table(path: Path, heading: str) -> list[tuple[str, str, str]]:
    """(key, default, meaning) cells of the first table after `heading` in a markdown file."""
    lines = path.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith(heading))
    while not lines[k].startswith("|"):
        k += 1
    rows = []
    for line in lines[k + 2 :]:
        if not line.startswith("|"):
            break
        rows.append(tuple(c.strip() for c in line.strip("|").split("|")))
    return rows


def split_top(text: str) -> list[str]:
    """Comma-separated parts, keeping bracketed lists whole."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += {"[": 1, "]": -1}.get(ch, 0)
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    return [*parts, cur.strip()]


PROSE = object()


def literal(text: str):
    """A documented value as TOML reads it ("—": unset); PROSE when it is words."""
    text = text.strip().strip("`")
    if text == "—":
        return None
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return PROSE


def same(doc, code) -> bool:
    if isinstance(doc, bool | str) or doc is None:
        return doc == code
    return np.shape(doc) == np.shape(code) and np.allclose(code, doc, rtol=0, atol=1e-12)


def documented_defaults(rows) -> list[tuple[str, str, object]]:
    """(section, key, documented text) for every default in a table, "" for the section's own row
    (`[[masters]]`); the per-operator defaults given in the meaning column as `key` (value)."""
    out = []
    for key_cell, default_cell, meaning in rows:
        tokens = re.findall(r"`([^`]+)`", key_cell)
        head = re.match(r"\[+([\w.]+)\]+\s*(.*)", tokens[0])
        section, names = (head[1], [head[2], *tokens[1:]]) if head else ("", tokens)
        values = split_top(default_cell)
        if "box around the task" in values and len(values) == len(names) - 1:  # one text, min and max
            values.insert(values.index("box around the task"), "box around the task")
        if len(values) != len(names):
            values = [default_cell] * len(names)  # prose with commas in it
        out += [(section, n, v) for n, v in zip(names, values, strict=True)]
        if section in ("masters", "copilot"):  # each: `tremor_m` (1e-4), `attentive` (false: ...)
            for name, text in re.findall(r"`(\w+)` \(([^):]+)", meaning):
                if literal(text) is not PROSE:
                    out.append((section, name, text))
            if section == "copilot" and "as a master" in meaning:
                out += [("copilot", n, v) for sec, n, v in out if sec == "masters" and n]
    return out


def check_defaults(rows, tmp_path: Path, strict: bool) -> int:
    """Each documented default against the code's; prose the test does not know fails when `strict`,
    else is skipped. Returns how many were compared."""
    s = scenario_from_dict({})
    d = s.to_dict()
    d["masters"] = d["masters"][0]  # the default masters are alike
    for op in (
        d["masters"],
        d["copilot"],
    ):  # unset (None) means the synthetic default; a recording has its own
        op["tremor_m"] = DEFAULT_TREMOR_M if op["tremor_m"] is None else op["tremor_m"]
    assert s.masters[0] == s.masters[1]
    (tmp_path / "stem_here.toml").write_text("")
    path = task_path(s).position_m(np.linspace(0.0, 10.0, 1001))
    lo, hi = np.asarray(d["safety"]["workspace_min_m"]), np.asarray(d["safety"]["workspace_max_m"])
    in_box = (path >= lo).all() and (path <= hi).all()
    words = {  # (section, key) → {documented text: holds}
        ("", "name"): {"file stem": load_scenario(tmp_path / "stem_here.toml").name == "stem_here"},
        ("link.events", ""): {"none": s.link.events == ()},
        ("masters", ""): {
            "two masters": len(s.masters) == 2,
            "two masters, no errors": len(s.masters) == 2 and not any(m.errors for m in s.masters),
        },
        ("copilot", ""): {
            "enabled": s.copilot.enabled,
            "enabled, no errors": s.copilot.enabled and not s.copilot.errors,
        },
        ("masters", "source"): {"unset": s.masters[0].source is None and s.masters[0].kind == "synthetic"},
        ("copilot", "source"): {"unset": s.copilot.source is None and s.copilot.kind == "synthetic"},
        ("restoration", "model"): {"shipped": s.restoration.model is None},
        ("arbitration", "model"): {"shipped": s.arbitration.model is None},
        ("arbitration", "mode"): {  # resolved from the task: the default task has a target
            '`"ddpg"` if the task has a target else `"consensus"`': s.arbitration.mode == "ddpg"
            and scenario_from_dict({"task": {"target": False}}).arbitration.mode == "consensus"
        },
        ("safety", "workspace_min_m"): {"box around the task": in_box},
        ("safety", "workspace_max_m"): {"box around the task": in_box},
    }
    compared, bad = 0, []
    for section, name, text in documented_defaults(rows):
        value = literal(text)
        if value is PROSE:
            known = words.get((section, name), {})
            if text not in known and not strict:
                continue
            ok = known.get(text, False)
        else:
            ok = same(value, d[section][name] if section else d[name])
        compared += 1
        if not ok:
            bad.append(f"[{section}] {name}: documented {text}")
    assert bad == []
    return compared


def test_defaults_match_the_readme_table(tmp_path):
    """Every default in README's "Scenario files" table, read from the table's text, is the code's."""
    rows = doc_table(ROOT / "README.md", "## Scenario files")
    assert len(rows) >= 22
    assert check_defaults(rows, tmp_path, strict=True) == len(documented_defaults(rows)) >= 50


def test_values_in_the_design_table_match_the_code(tmp_path):
    """docs/DESIGN.md's table where it gives values (not prose such as "once it exists")."""
    rows = doc_table(ROOT / "docs" / "DESIGN.md", "Scenario file (TOML)")
    assert check_defaults(rows, tmp_path, strict=False) >= 25


@pytest.mark.parametrize("name", ["triple_pilot", "dual_pilot"])
def test_shipped_scenarios_load(name):
    s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    assert s.name == name
    assert len(s.masters) == (2 if name == "triple_pilot" else 1)
    delay = 0.5 if name == "triple_pilot" else 0.0
    assert s.link.forward_delay_s == delay and s.link.backward_delay_s == delay


@pytest.mark.parametrize(
    "data, key",
    [
        ({"link": {"forward_delay_s": -0.1}}, "$.link.forward_delay_s"),
        ({"task": {"period_s": 0}}, "$.task.period_s"),
        ({"masters": []}, "$.masters"),
        ({"bogus": 1}, "bogus"),
        ({"link": {"jitter": 0.1}}, "jitter"),
        ({"task": {"radius_m": "big"}}, "$.task.radius_m"),
        ({"task": {"shape": "square"}}, "$.task.shape"),
        ({"link": {"loss": 1.0}}, "$.link.loss"),
        ({"control_rate_hz": 0}, "$.control_rate_hz"),
        (
            {"masters": [{"errors": [{"start_s": 1, "duration_s": 1, "amplitude_m": 0.1, "axis": "w"}]}]},
            "$.masters[0].errors[0].axis",
        ),
        ({"masters": [{"errors": [{"start_s": 1, "amplitude_m": 0.1}]}]}, "duration_s"),
        ({"arbitration": {"weight_bounds": [0.6, 0.4]}}, "$.arbitration.weight_bounds"),
        ({"task": {"target": False}, "arbitration": {"mode": "ddpg"}}, "$.arbitration.mode"),  # reads it
        ({"masters": [{"source": "replay"}]}, "$.masters[0].source"),
        ({"masters": [{"source": "console", "replay_csv": "x.csv"}]}, "$.masters[0].replay_csv"),
        (
            {"masters": [{"source": "console", "disengaged": [{"start_s": 1, "duration_s": 1}]}]},
            "$.masters[0]",
        ),
        (
            {"arbitration": {"weight_bounds": [0.0, 0.5], "fixed_copilot_weight": 0.8}},
            "$.arbitration.fixed_copilot_weight",
        ),
        ({"duration_s": 1.0, "warmup_s": 2.0}, "$.warmup_s"),
        (
            {"safety": {"workspace_min_m": [1, 0, 0], "workspace_max_m": [0.5, 1, 1]}},
            "$.safety.workspace_min_m",
        ),
    ],
)
def test_bad_values_fail_naming_the_key(data, key):
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(data)
    msg = str(exc.value)
    assert key in msg
    assert "\n" not in msg


def test_file_errors_are_one_line_and_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[link]\nforward_delay_s = -1\n")
    with pytest.raises(ScenarioError, match=r"bad\.toml.*forward_delay_s"):
        load_scenario(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("duration_s = = 3\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(broken)
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "missing.toml")


def test_name_defaults_to_file_stem_and_resolved_dict_round_trips(tmp_path):
    f = tmp_path / "my_run.toml"
    f.write_text("duration_s = 6\n[[masters]]\nseed = 7\n")
    s = load_scenario(f)
    assert s.name == "my_run" and s.duration_s == 6.0 and len(s.masters) == 1
    assert s.master_seed(0) == 7
    again = scenario_from_dict(s.to_dict())
    assert again == s


def test_self_defeating_safety_settings_are_warned_about():
    """Valid but self-defeating: stale_after_s inside the delay, a watchdog within one retransmission."""
    assert scenario_warnings(scenario_from_dict({})) == []
    slow = scenario_from_dict({"link": {"forward_delay_s": 1.2}})
    assert [w for w in scenario_warnings(slow) if "stale_after_s" in w]
    lossy = scenario_from_dict({"link": {"loss": 0.01}})
    assert [w for w in scenario_warnings(lossy) if "watchdog_timeout_ms" in w]
    fine = scenario_from_dict({"link": {"loss": 0.01}, "safety": {"watchdog_timeout_ms": 300.0}})
    assert scenario_warnings(fine) == []


def test_replay_csv_and_disengaged_build_the_operators_and_deadmen(tmp_path):
    """`replay_csv` replaces the synthetic operator by the recording; `disengaged` windows release its
    deadman for [start_s, start_s + duration_s); the co-pilots share both."""
    rec = tmp_path / "rec.csv"
    t = np.arange(0.0, 4.01, 0.1)
    write_csv(rec, t, np.stack([0.5 + 0.01 * t, -0.02 * t, np.full_like(t, 0.2)], axis=1))
    f = tmp_path / "s.toml"
    f.write_text(
        f"""
duration_s = 4.0

[[masters]]
replay_csv = "{rec}"
disengaged = [{{ start_s = 1.0, duration_s = 0.5 }}]

[[masters]]
disengaged = [{{ start_s = 0.5, duration_s = 0.25 }}, {{ start_s = 2.0, duration_s = 1.0 }}]

[copilot]
n_operators = 2
replay_csv = "{rec}"
disengaged = [{{ start_s = 3.0, duration_s = 0.5 }}]
"""
    )
    s = load_scenario(f)
    m = master_operators(s)
    assert isinstance(m[0], ReplayOperator) and isinstance(m[1], SyntheticOperator)
    np.testing.assert_allclose(m[0].position_m(1.25), [0.5125, -0.025, 0.2], atol=1e-12)  # interpolated
    np.testing.assert_allclose(m[0].position_m(9.0), [0.54, -0.08, 0.2], atol=1e-12)  # held at the end
    c = copilot_operators(s)
    assert len(c) == 2 and all(isinstance(op, ReplayOperator) for op in c)
    np.testing.assert_allclose(c[1].position_m(2.05), [0.5205, -0.041, 0.2], atol=1e-12)

    def engaged(deadmen, times):
        return [[d.engaged(x) for x in times] for d in deadmen]

    times = [0.0, 0.49, 0.5, 0.74, 0.75, 0.99, 1.0, 1.49, 1.5, 1.99, 2.0, 2.99, 3.0, 3.49, 3.5]
    assert engaged(master_deadmen(s), times) == [
        [True, True, True, True, True, True, False, False, True, True, True, True, True, True, True],
        [True, True, False, False, True, True, True, True, True, True, False, False, True, True, True],
    ]
    assert engaged(copilot_deadmen(s), times) == 2 * [12 * [True] + [False, False, True]]
    cfg = MasterConfig.from_scenario(s)
    st = MasterStation(cfg, m, t0_ns=0, epoch=1, signals=SignalLog("m"), deadmen=master_deadmen(s))
    sent = []
    for k in range(350):  # the station drops each released master from the fusion
        st.step(k * 10_000_000, lambda _c, msg: sent.append(msg.n_operators))
    one = [50 <= k < 75 or 100 <= k < 150 or 200 <= k < 300 for k in range(350)]
    assert sent == [1 if o else 2 for o in one]
    plain = scenario_from_dict({})
    assert all(isinstance(op, SyntheticOperator) for op in master_operators(plain) + copilot_operators(plain))
    assert engaged(master_deadmen(plain) + copilot_deadmen(plain), times) == 3 * [15 * [True]]


def test_a_relative_replay_csv_is_read_from_the_repo_root(tmp_path, monkeypatch):
    """As a `model` path: the same file whatever the station's working directory."""
    from common import assembly

    t = np.linspace(0.0, 1.0, 11)
    write_csv(tmp_path / "rec.csv", t, np.column_stack([t, 2 * t, 3 * t]))
    from common import provenance

    monkeypatch.setattr(provenance, "REPO_ROOT", tmp_path)
    monkeypatch.chdir(tmp_path.parent)  # not where the file is
    s = scenario_from_dict({"masters": [{"replay_csv": "rec.csv"}, {}]})
    op = assembly.make_operator(s.masters[0], assembly.task_path(s), seed=0)
    assert isinstance(op, ReplayOperator)
    np.testing.assert_allclose(op.position_m(0.5), [0.5, 1.0, 1.5])
