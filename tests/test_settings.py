"""Nested settings: tables, precedence, round trips and the messages for the old layout."""

import dataclasses

import pytest

from obsanalysis.errors import ConfigError
from obsanalysis.settings import (
    SECTION_OF,
    SECTIONS,
    TABLES,
    NMPCSettings,
    Settings,
    flat_values,
    flatten,
    from_dict,
    load_config_file,
    make_settings,
)


def test_field_names_are_unique_across_the_tables():
    names = [f.name for cls in SECTIONS.values() for f in dataclasses.fields(cls)]
    assert len(names) == len(set(names)) == len(SECTION_OF)
    assert TABLES[-1] == "supervisor"


def test_precedence_defaults_model_file_flags():
    s = make_settings()
    assert s.scenario.model == "unicycle" and s.scenario.x0 == (-5.0, -5.0, 0.0)  # model's
    s = make_settings({"nmpc": {"horizon": 2.0, "alpha": 0.9}, "scenario": {"seed": 4}},
                      alpha=0.3)
    assert (s.nmpc.horizon, s.nmpc.alpha, s.scenario.seed) == (2.0, 0.3, 4)
    assert s.N == 10 and s.steps == 600
    fish = make_settings(model="fish")
    assert fish.simulation.dt != s.simulation.dt and fish.supervisor  # the fish's defaults


def test_settings_are_frozen_and_replace_by_bare_name():
    s = make_settings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.nmpc.alpha = 0.1
    t = s.replace(alpha=0.2, seed=3, duration=10.0)
    assert (t.nmpc.alpha, t.scenario.seed, t.simulation.duration) == (0.2, 3, 10.0)
    assert s.nmpc.alpha == 0.5  # unchanged
    assert s.replace(nmpc=NMPCSettings(horizon=0.4)).N == 2
    with pytest.raises(ConfigError, match="unknown setting 'nope'"):
        s.replace(nope=1)
    with pytest.raises(ConfigError, match="alpha must be in"):
        s.replace(alpha=2.0)


def test_filled_validates_as_replace_does_against_the_given_plant():
    from obsanalysis.models.plants import plant

    s = make_settings()
    spec = plant("unicycle")
    t = s.filled(spec, alpha=0.2, u0=(0.0, 0.0))
    assert t == s.replace(alpha=0.2, u0=(0.0, 0.0)) and type(t) is Settings
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.nmpc = NMPCSettings()
    with pytest.raises(ConfigError, match="alpha must be in"):
        s.filled(spec, alpha=2.0)
    with pytest.raises(ConfigError, match="has no supervisor"):
        s.filled(spec, supervisor={"z_max": 3.0})
    with pytest.raises(ValueError, match="keeps the model"):
        s.filled(spec, model="fish")


def test_round_trip_through_a_results_record():
    s = make_settings({"ekf": {"filter": "full"}, "nmpc": {"u_max": [0.2, 0.5]}},
                      model="unicycle", target="moving")
    d = s.to_dict()
    assert set(d) == set(TABLES) and d["nmpc"]["u_max"] == [0.2, 0.5]
    assert from_dict({**d, "state_names": ["x_r"], "assumptions": {}}) == s
    flat = flatten(d)
    assert flat["u_max"] == [0.2, 0.5] and flat["filter"] == "full"
    assert flatten({"alpha": 0.3}) == {"alpha": 0.3}  # an older, flat record


def _asdict_record(s: Settings) -> dict:
    """The record as ``dataclasses.asdict`` makes it (each part's tuples as lists)."""
    d = dataclasses.asdict(s)
    for part in d.values():
        for k, v in part.items():
            if isinstance(v, tuple):
                part[k] = list(v)
    return d


def test_the_record_is_asdicts_and_the_key_is_computed_once():
    s = make_settings({"nmpc": {"state_limits": {"psi": (-1.0, 1.0)}, "u_max": [0.2, 0.5]},
                       "scenario": {"state_std": {"psi": 0.01}},
                       "ekf": {"filter_noise": {"r": 0.2}}},
                      model="unicycle", target="moving", alpha=0.3)
    for c in (s, Settings(), s.replace(seed=4)):
        d = c.to_dict()
        assert d == _asdict_record(c)  # == tells a tuple from a list
        assert all(type(d[t]) is dict for t in TABLES)
    d = s.to_dict()
    d["nmpc"]["state_limits"]["psi"] = (0.0, 0.0)  # a copy: the settings are untouched
    assert s.nmpc.state_limits["psi"] == (-1.0, 1.0)
    k = s.key("1.0")
    assert s.key("1.0") == k and s.key("2.0") != k
    assert s.replace(seed=4).key("1.0") != k
    assert make_settings({"nmpc": {"state_limits": {"psi": (-1.0, 1.0)}, "u_max": [0.2, 0.5]},
                          "scenario": {"state_std": {"psi": 0.01}},
                          "ekf": {"filter_noise": {"r": 0.2}}},
                         model="unicycle", target="moving", alpha=0.3).key("1.0") == k


@pytest.mark.parametrize("tables,match", [
    ({"dt": 0.1}, "'dt' belongs in a table: write it under [simulation]"),
    ({"divergence_window": 3}, "moved: write it as window = ... under [divergence]"),
    ({"nees_bound": 9.0}, "write it under [divergence]"),
    ({"nmpc": {"seed": 1}}, "[nmpc] has no key 'seed': it belongs under [scenario]"),
    ({"ekf": {"divergence_error": 1}}, "write it as error = ... under [divergence]"),
    ({"scenario": {"colour": 1}}, "[scenario] has no key 'colour': its keys are model"),
    ({"nmpc": [1, 2]}, "[nmpc] must be a table"),
    ({"weather": {}}, "unknown configuration key 'weather'"),
])
def test_old_flat_keys_and_misplaced_keys_name_their_table(tables, match):
    with pytest.raises(ConfigError, match=match.replace("[", r"\[").replace("]", r"\]")):
        flat_values(tables)


def test_config_file_is_checked_when_read(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[simulation]\nduration = 5\n[nmpc]\nmetric = 'O3'\n")
    tables = load_config_file(p)
    s = make_settings(tables)
    assert s.simulation.duration == 5.0 and isinstance(s.simulation.duration, float)
    assert s.nmpc.metric == "O3"
    p.write_text("duration = 5\n")
    with pytest.raises(ConfigError, match=r"c\.toml: configuration key 'duration'"):
        load_config_file(p)


def test_a_bad_value_names_the_field():
    with pytest.raises(ConfigError, match="unknown filter 'kalman'"):
        make_settings({"ekf": {"filter": "kalman"}})
    with pytest.raises(ConfigError, match="x0 must be a list of numbers"):
        make_settings({"scenario": {"x0": "here"}})
    with pytest.raises(ConfigError, match="must be Settings|must be NMPCSettings"):
        Settings(nmpc={"alpha": 0.3})
