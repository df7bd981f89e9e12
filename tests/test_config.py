import pytest

from evloc_drake.scenarios.config import (ConfigError, Scenario, apply_overrides, parse_experiment,
                                          validate)


def test_defaults_validate():
    validate(Scenario())


def test_override_types_and_values():
    sc = apply_overrides(Scenario(), ["trigger.ra_lim=1.2", "filter.name=EKF5s4m", "duration=60"])
    assert sc.trigger.ra_lim == 1.2 and sc.filter.name == "EKF5s4m" and sc.duration == 60.0
    assert Scenario().trigger.ra_lim == 0.5  # the base is not modified


@pytest.mark.parametrize("assignment, words", [
    ("trigger.ra_lim=-1", ["trigger.ra_lim", "-1", "allowed"]),
    ("link.loss=1.5", ["link.loss", "1.5", "[0.0, 1.0]"]),
    ("filter.name=KF9", ["filter.name", "KF9", "KF2s4m"]),
    ("trigger.ra_lim=abc", ["trigger.ra_lim", "abc", "float"]),
    ("nosuch.field=1", ["nosuch.field"]),
    ("duration", ["key=value"]),
    ("navigation.lookahead_time=-1", ["navigation.lookahead_time", "-1", "[0.0, 10.0]"]),
    ("navigation.lookahead_time=abc", ["navigation.lookahead_time", "abc", "float"]),
])
def test_bad_override_names_field_value_and_range(assignment, words):
    with pytest.raises(ConfigError) as e:
        apply_overrides(Scenario(), [assignment])
    for w in words:
        assert w in str(e.value)


def test_bad_yaml_value_names_field():
    with pytest.raises(ConfigError) as e:
        parse_experiment("scenario:\n  link:\n    latency: fast\n")
    assert "scenario.link.latency" in str(e.value) and "fast" in str(e.value)
    with pytest.raises(ConfigError) as e:
        parse_experiment("scenario:\n  trigger:\n    ra_lim: -3\n")
    assert "trigger.ra_lim" in str(e.value) and "-3" in str(e.value)
    with pytest.raises(ConfigError) as e:
        parse_experiment("scenario:\n  trigger:\n    ra_limit: 3\n")
    assert "ra_limit" in str(e.value) and "ra_lim" in str(e.value)


def test_robot_filter_mismatch_refused():
    with pytest.raises(ConfigError) as e:
        apply_overrides(Scenario(), ["robot.kind=ackermann"])
    assert "KF2s4m" in str(e.value)


def test_unknown_override_suggests_the_closest_field_and_lists_the_allowed_ones():
    with pytest.raises(ConfigError) as e:
        apply_overrides(Scenario(), ["durration=120"])
    msg = str(e.value)
    assert "durration is not a known field" in msg and "did you mean 'duration'" in msg and "trigger" in msg
    with pytest.raises(ConfigError, match="did you mean 'ra_lim'"):
        apply_overrides(Scenario(), ["trigger.ralim=2"])


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", ".nan", ".inf"])
def test_non_finite_override_is_refused_as_such(text):
    with pytest.raises(ConfigError, match="expected a finite number"):
        apply_overrides(Scenario(), [f"trigger.ra_lim={text}"])


def test_cli_counts_are_checked():
    from evloc_drake import cli
    p = cli.build_parser()
    for argv in (["sweep", "f.yaml", "--seeds", "0"], ["sweep", "f.yaml", "--seeds", "-2"],
                 ["run", "--jobs", "-3"], ["sweep", "f.yaml", "--seeds", "two"]):
        with pytest.raises(SystemExit) as e:
            p.parse_args(argv)
        assert e.value.code == 2
    assert p.parse_args(["sweep", "f.yaml"]).seeds is None         # the file's sweep: seeds
    assert p.parse_args(["run", "--jobs", "0"]).jobs == 0             # 0 = one per core


# --------------------------------------------------------------------------- issue 10: nothing bad gets in

from evloc_drake.scenarios import config as cfgmod  # noqa: E402


@pytest.mark.parametrize("text, words", [
    ("", ["empty"]),                                            # was TypeError
    ("# only a comment\n", ["empty"]),                          # was RuntimeError
    ("scenario:\n  filter: ~\n", ["scenario.filter", "mapping"]),   # was AssertionError
    ("[" * 20000, ["not valid YAML"]),                          # was RecursionError
    ("scenario: {a: 1, a: 2}\n", ["duplicate", "a"]),
    ("scenario:\n  seed: *x\n", ["not valid YAML"]),
    ("scenario:\n  trigger: !Foo {kind: trace}\n", ["trigger"]),
])
def test_malformed_documents_are_config_errors(text, words):
    with pytest.raises(ConfigError) as e:
        parse_experiment(text)
    for w in words:
        assert w in str(e.value)
    assert "\n" not in str(e.value).strip() or "YAML" in str(e.value)


def test_unreadable_files_are_config_errors_naming_the_file(tmp_path):
    with pytest.raises(ConfigError, match="is a directory"):
        cfgmod.load_experiment(tmp_path)
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes("title: caf\xe9\n".encode("latin-1"))      # was UnicodeDecodeError
    with pytest.raises(ConfigError) as e:
        cfgmod.load_experiment(bad)
    assert "latin1.yaml" in str(e.value) and "UTF-8" in str(e.value)


@pytest.mark.parametrize("assignment, words", [
    ("log_period=[1,2", ["log_period", "[1,2"]),               # raw PyYAML ParserError before
    ("seed=*a", ["seed", "*a"]),                                # ComposerError
    ("duration=@", ["duration", "@"]),                          # ScannerError
    ("filter.Q=[a]", ["filter.Q", "float"]),                    # TypeError
    ("robot[0].kind=x", ["robot", "not a list"]),               # TypeError
    ("filter=[1]", ["filter", "section"]),                      # AttributeError
    ("navigation.origin=[1]", ["navigation.origin", "2 numbers"]),
    ("robot.x0=[.nan, 0, 0]", ["robot.x0", "finite"]),
    ("robot.x0=[1e300, 0, 0]", ["robot.x0", "range"]),
    ("sensors.gyro_noise=-1", ["sensors.gyro_noise", "range"]),
    ("sensors.accel_noise=1e300", ["sensors.accel_noise", "range"]),
    ("duration=1:30", ["duration", "1:30"]),                    # sexagesimal: was 90
    ("duration=1_000", ["duration", "1_000"]),
    ("duration=" + "9" * 400, ["duration"]),                    # int too large for a float
    ("trigger.abrupt_motion=yes", ["trigger.abrupt_motion", "bool"]),   # YAML 1.1 bool
    ("filter.R_p=[1e-4,1e-4]", ["filter.R_p", "expected 3"]),           # a traceback in make_filter before
    ("filter.Q=[1,2]", ["filter.Q", "KF2s4m", "expected 5"]),
    ("filter.R_v=[1,2,3]", ["filter.R_v", "KF2s4m", "expected 4"]),
])
def test_bad_overrides_are_config_errors(assignment, words):
    with pytest.raises(ConfigError) as e:
        apply_overrides(Scenario(), [assignment])
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_filter_diagonals_of_the_right_length_are_accepted():
    s = apply_overrides(Scenario(), ["filter.R_p=[1e-4,1e-4,1e-4]", "filter.Q=[1,1,1,1,1]", "filter.R_v=[1,1,1,1]"])
    assert s.filter.R_p == [1e-4, 1e-4, 1e-4] and len(s.filter.Q) == 5
    s = apply_overrides(Scenario(), ["filter.name=KF2e4m", "robot.kind=ackermann", f"filter.Q=[{','.join(['1'] * 5)}]"])
    assert len(s.filter.Q) == 5


@pytest.mark.parametrize("section, field, value", [
    ("sensors", "gyro_noise", ".nan"),      # was accepted, then 1199 of 1200 z_v rejected
    ("sensors", "accel_noise", ".inf"),     # was accepted, then overflow mid-run
    ("sensors", "accel_noise", "-.inf"),
    ("sensors", "camera_noise_xy", "-0.1"),
    ("robot", "x0", "[.nan, 0, 0]"),        # passed validation, failed at run time
    ("navigation", "origin", "[1]"),
    ("filter", "Q", "[.inf, 1, 1, 1]"),
])
def test_non_finite_or_implausible_file_values_are_refused(section, field, value):
    with pytest.raises(ConfigError) as e:
        parse_experiment(f"scenario:\n  {section}:\n    {field}: {value}\n")
    assert f"{section}.{field}" in str(e.value)


def test_every_float_field_refuses_non_finite_values_in_files_and_overrides():
    paths = []

    def walk(obj, prefix):
        import dataclasses as dc
        for f in dc.fields(obj):
            v = getattr(obj, f.name)
            if dc.is_dataclass(v):
                walk(v, f"{prefix}{f.name}.")
            elif isinstance(v, float):
                paths.append(f"{prefix}{f.name}")
    walk(Scenario(), "")
    assert len(paths) > 30
    for p in paths:
        for text in (".nan", ".inf", "-.inf"):
            with pytest.raises(ConfigError, match="finite"):
                apply_overrides(Scenario(), [f"{p}={text}"])
        *sec, leaf = p.split(".")
        doc = "scenario:\n" + "".join("  " * (i + 1) + s + ":\n" for i, s in enumerate(sec))
        doc += "  " * (len(sec) + 1) + f"{leaf}: .nan\n"
        with pytest.raises(ConfigError, match="finite"):
            parse_experiment(doc)


def test_numbers_are_parsed_as_yaml_1_2():
    sc = parse_experiment("scenario:\n  duration: 010\n  seed: 010\n").scenario
    assert sc.duration == 10.0 and sc.seed == 10                # YAML 1.1 read 8 (octal)
    assert parse_experiment("scenario:\n  duration: 1e3\n").scenario.duration == 1000.0   # was "expected float"
    assert parse_experiment("scenario:\n  duration: 0x10\n").scenario.duration == 16.0
    assert apply_overrides(Scenario(), ["duration=1e3"]).duration == 1000.0
    assert apply_overrides(Scenario(), ["duration=010", "seed=0o17"]).duration == 10.0
    assert apply_overrides(Scenario(), ["seed=0o17"]).seed == 15
    with pytest.raises(ConfigError, match="1:30"):
        parse_experiment("scenario:\n  duration: 1:30\n")         # YAML 1.1 read 90
    with pytest.raises(ConfigError):
        parse_experiment("scenario:\n  trigger:\n    abrupt_motion: yes\n")
    assert parse_experiment("scenario:\n  trigger:\n    abrupt_motion: false\n").scenario.trigger.abrupt_motion is False
    # strings that look like numbers to YAML 1.1 stay what the schema says
    exp = parse_experiment("title: '010'\nscenario:\n  filter:\n    name: EKF5s4m\n")
    assert exp.title == "010" and exp.scenario.filter.name == "EKF5s4m"


def test_value_bounds_name_existing_fields():
    # the extra bounds checked by check_values must name fields of the schema (a rename is caught here)
    from evloc_drake.validation import get_field
    for path in cfgmod._VALUE_BOUNDS:
        get_field(Scenario(), path)


def test_good_files_still_load(tmp_path):
    exp = parse_experiment("title: t\nscenario:\n  duration: 60\n  robot:\n    x0: [0.5, 0.5, 0]\n"
                           "variants:\n  - label: a\n    set: [trigger.ra_lim=0.8]\n")
    assert exp.scenario.duration == 60.0 and exp.scenario.robot.x0 == [0.5, 0.5, 0.0]
    assert exp.variants[0].set == ["trigger.ra_lim=0.8"]
    with pytest.raises(ConfigError, match="variants\\[0\\]"):
        parse_experiment("variants:\n  - label: a\n    set: [trigger.ra_lim=-1]\n")


@pytest.mark.parametrize("argv_tail, content", [
    ([], ""), ([], "# nothing\n"), ([], "scenario:\n  filter: ~\n"), ([], "[" * 20000),
    ([], b"title: caf\xe9\n"), (["--set", "log_period=[1,2"], "title: x\n"), (["--set", "seed=*a"], "title: x\n"),
    (["--set", "duration=@"], "title: x\n"), (["--set", "filter.Q=[a]"], "title: x\n"),
    (["--set", "robot[0].kind=x"], "title: x\n"), (["--set", "filter=[1]"], "title: x\n"),
    (["--set", "sensors.gyro_noise=.nan"], "title: x\n"), (["--set", "navigation.origin=[1]"], "title: x\n"),
])
def test_evloc_run_user_errors_are_one_line_exit_2(tmp_path, capsys, argv_tail, content):
    from evloc_drake import cli
    f = tmp_path / "d.yaml"
    f.write_bytes(content if isinstance(content, bytes) else content.encode())
    assert cli.main(["run", str(f), "--out", str(tmp_path / "o")] + argv_tail) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("evloc: ") and len(err.splitlines()) == 1 and "Traceback" not in err


def test_evloc_run_directory_and_missing_file_exit_2(tmp_path, capsys):
    from evloc_drake import cli
    assert cli.main(["run", str(tmp_path)]) == 2
    assert cli.main(["run", str(tmp_path / "nope.yaml")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and all(l.startswith("evloc: ") for l in lines)


def test_user_overrides_keep_each_variants_own_fields():
    """``evloc run FILE --set trigger.kind=budget``: the local-only and odometry rows keep their own
    ``trigger.kind=none`` / ``filter.name=ODOMETRY``; the EBGC row gets the user's value."""
    from evloc_drake.scenarios.config import load_experiment, variant_scenarios
    from pathlib import Path
    exp = load_experiment(Path(__file__).resolve().parent.parent / "diagrams" / "differential_square_30min.yaml")
    runs = dict(variant_scenarios(exp, ["trigger.kind=budget", "trigger.budget_per_min=2",
                                        "filter.name=EKF5s4m", "duration=60"]))
    assert runs["odometry"].trigger.kind == "none" and runs["odometry"].filter.name == "ODOMETRY"
    assert runs["KF (local)"].trigger.kind == "none" and runs["KF (local)"].filter.name == "EKF5s4m"
    assert runs["KF EBGC"].trigger.kind == "budget" and runs["KF EBGC"].trigger.budget_per_min == 2
    assert all(sc.duration == 60 for sc in runs.values())


def test_an_override_error_lists_the_files_own_fields_or_names_the_variant():
    """A key wrong for the file's scenario gets that scenario's fields (not the first variant's); a key
    fine there but wrong for one variant names the variant and its own settings."""
    from evloc_drake.scenarios.config import load_experiment, variant_scenarios
    from pathlib import Path
    exp = load_experiment(Path(__file__).resolve().parent.parent / "diagrams" / "differential_square_30min.yaml")
    with pytest.raises(ConfigError) as e:
        variant_scenarios(exp, ["trigger.foo=1"])
    assert str(e.value).startswith("trigger.foo is not a known field") and "ra_lim" in str(e.value)
    from evloc_drake.scenarios.config import Variant
    exp.variants.append(Variant(label="periodic", set=["trigger.kind=periodic"]))
    with pytest.raises(ConfigError, match=r"^variant 'periodic' \(trigger.kind=periodic\): trigger.ra_lim is "
                                          r"not a field of trigger.kind=periodic"):
        variant_scenarios(exp, ["trigger.ra_lim=1"])


def test_lookahead_longer_than_ten_metres_is_refused():
    """The look-ahead distance lookahead_time * speed is bounded like navigation.lookahead (10 m): a
    longer one wraps round a lab-sized path and the robot stands still."""
    apply_overrides(Scenario(), ["navigation.speed=1.0", "navigation.lookahead_time=10"])   # exactly 10 m
    with pytest.raises(ConfigError, match=r"navigation.lookahead_time = 10.0 is not allowed at navigation.speed = "
                                          r"2.0: the look-ahead lookahead_time \* speed = 20 m exceeds 10 m"):
        apply_overrides(Scenario(), ["navigation.speed=2.0", "navigation.lookahead_time=10"])


@pytest.mark.parametrize("argv", [["run", "--jobs", "-1"], ["run", "--bogus"], [], ["sweep"],
                                  ["export-c"], ["hil", "demo", "--duration", "x"]])
def test_evloc_usage_errors_are_one_line_exit_2(capsys, argv):
    """argparse's own errors (a bad flag, a missing argument) are one line too, without the usage block."""
    from evloc_drake import cli
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("evloc") and "error: " in err[0] and "usage:" not in err[0], err


def test_benchmark_usage_errors_are_one_line_exit_2():
    """The benchmark scripts use the same parser: ``benchmarks/consistency.py --set foo=1`` is one line."""
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    for args in (["benchmarks/consistency.py", "--set", "foo=1"], ["benchmarks/filter_cost.py", "--steps", "5"]):
        out = subprocess.run([sys.executable, *args], cwd=root, capture_output=True, text=True, timeout=120)
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2 and len(lines) == 1 and "error: " in lines[0], out.stderr
