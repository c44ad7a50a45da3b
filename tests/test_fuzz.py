"""Fuzzing: every bad study spec gets a clear one-line error, every bad API query a 4xx, never a 500."""

import string
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from wqe.study.spec import SpecError, StudySpec, parse_spec, validate_spec
from wqe.study.worker import work
from wqe.web.app import create_app

from helpers import new_study

FIELDS = ["description", "envs", "members", "aggregations", "modes", "runs", "steps", "test_interval",
          "metric_window", "best_single", "seed", "td_units", "weight_lr", "env_options", "source", "groups",
          "ensembles", "size", "sampler", "defaults", "pendulum", "swimmer", "hidden1", "tau", "bogus"]
scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12), st.floats(allow_nan=True),
                    st.text(max_size=12), st.sampled_from(["pendulum", "swimmer", "average", "softmax_tderror",
                                                           "online", "presets", "random", "inline", "3good"]))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.sampled_from(FIELDS), inner, max_size=4)),
                      max_leaves=12)
specs = st.dictionaries(st.sampled_from(FIELDS), values, max_size=10)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(specs)
def test_spec_validation_never_raises_anything_but_a_one_line_spec_error(data):
    try:
        result = validate_spec(data, "fuzz.toml")
    except SpecError as err:
        msg = str(err)
        assert msg.startswith("fuzz.toml") and "\n" not in msg
    else:
        assert isinstance(result, StudySpec)


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet=string.printable, max_size=200))
def test_spec_parser_on_arbitrary_text(text):
    try:
        parse_spec(text, "fuzz.toml")
    except SpecError as err:
        assert "\n" not in str(err)


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('fuzz') / 'wqe.db'}"
    new_study(url, """
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 1
steps = 100
test_interval = 1
[members]
source = "inline"
defaults = { hidden1 = 4, hidden2 = 4, observation_steps = 50 }
[members.groups]
g = [{}, {}]
""")
    work(url)
    return TestClient(create_app(url), base_url="http://localhost", raise_server_exceptions=False)


ENDPOINTS = ["/api/studies/{s}", "/api/studies/{s}/tables", "/api/studies/{s}/curves", "/api/studies/{s}/weights",
             "/api/studies/{s}/pairs", "/api/studies/{s}/runs", "/api/runs/{r}", "/api/runs/{r}/points",
             "/api/studies/{s}/tables/{t}.csv", "/studies/{s}", "/runs/{r}", "/api/studies/{s}/version",
             "/api/studies/{s}/runs.csv", "/api/runs/{r}/points.csv"]
PARAMS = ["env", "group", "aggregation", "mode", "max_points", "ensemble_id", "a", "b", "after_test",
          "after_episode", "status"]
junk = st.one_of(st.text(max_size=20), st.integers(-10**20, 10**20).map(str), st.sampled_from(
    ["pendulum", "average", "softmax_tderror", "online", "1", "-1", "0", "1e309", "nan", "g", "done"]))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(ENDPOINTS), st.one_of(st.just("s"), junk), st.one_of(st.just("1"), junk),
       st.dictionaries(st.sampled_from(PARAMS), junk, max_size=5))
def test_api_query_parameters_never_give_500(client, endpoint, study, run, params):
    path = endpoint.format(s=quote(study, safe=""), r=quote(run, safe=""), t=quote(study, safe=""))
    resp = client.get(path, params=params)
    assert resp.status_code in (200, 404, 422), (path, params, resp.status_code, resp.text[:300])
