"""One configuration: the online analysis is built from the scene's MetricsConfig through one table."""

from __future__ import annotations

import inspect
from operator import attrgetter

from gelstream.analysis.online import CONFIG_KEYS, OnlineAnalysis
from gelstream.contract.scene import MetricsConfig, StressModelConfig, load_scene


def test_every_metrics_knob_reaches_the_analysis_and_the_defaults_agree():
    params = inspect.signature(OnlineAnalysis.__init__).parameters
    paths = set(CONFIG_KEYS.values())
    expected = {f for f in MetricsConfig.model_fields if f not in ("events", "stress_model")}
    expected |= {f"stress_model.{f}" for f in StressModelConfig.model_fields}
    assert paths == expected, "a MetricsConfig field without an OnlineAnalysis knob, or the reverse"
    defaults = MetricsConfig()
    for key, path in CONFIG_KEYS.items():
        assert key in params, key
        assert params[key].default == attrgetter(path)(defaults), f"{key} default differs from metrics.{path}"


def test_from_config_passes_non_default_values(tmp_path, monkeypatch):
    from gelstream.tests.stream_helpers import write_scene

    scene = load_scene(write_scene(tmp_path))
    m = scene.metrics.model_copy(update={"strain_fit_k": 5, "intermittency_history_frames": 7,
                                         "stress_model": StressModelConfig(G=3.0, tensor=True)})
    seen = {}
    original = OnlineAnalysis.__init__

    def spy(self, **kw):
        seen.update(kw)
        original(self, **kw)

    monkeypatch.setattr(OnlineAnalysis, "__init__", spy)
    OnlineAnalysis.from_config(m, interval_s=2.0)
    assert (seen["strain_fit_k"], seen["history_frames"], seen["G"], seen["stress_tensor"]) == (5, 7, 3.0, True)
    assert seen["interval_s"] == 2.0
