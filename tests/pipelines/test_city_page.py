"""The report page's city view in a real browser (Debian's headless chromium through Selenium, as
test_report_page): the city table, the lazily drawn city map, its layers, colouring and zoom."""

from __future__ import annotations

import json

import pytest

from histrackmap.metrics import MetricsConfig
from histrackmap.predictors.simulate import noise_level
from histrackmap.tracking import TrackerConfig
from histrackmap.types import Roi
from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.stages.city import city_stage_config
from pipelines.stages.common import DatasetRef
from pipelines.stages.evaluate import EvaluateConfig
from pipelines.stages.merge import MergeStageConfig
from pipelines.stages.predict import PredictConfig
from pipelines.stages.report import HTML_FILE, ReportConfig

@pytest.fixture(scope="module")
def city_run(nuscenes_root, tmp_path_factory):
    store = ArtifactStore(tmp_path_factory.mktemp("cache"))
    predict = PredictConfig("simulate", simulate=noise_level(1, emit_track_ids=True), tracker=TrackerConfig())
    plan = RunPlan(datasets=(DatasetRef("nuscenes", str(nuscenes_root), "mini_val"),), predict=predict,
                   merge=MergeStageConfig(), evaluate=EvaluateConfig(MetricsConfig()),
                   report=ReportConfig(predictor="simulate", splits=(("nuscenes", "mini_val"),)),
                   city=city_stage_config(Roi()))
    result = run_plan(plan, store, SyncExecutor(), progress=False)
    assert result.ok, result.failures
    return result


def test_city_table_and_map_layers(browser, city_run):
    browser.get(city_run.report.file(HTML_FILE).as_uri())
    assert browser.execute_script("return performance.getEntriesByType('resource').length") == 0  # offline
    rows = browser.execute_script("return Array.prototype.map.call(document.querySelectorAll('#cities tbody tr'),"
                                  " function(r){return r.cells[1].textContent;})")
    [(dataset, location)] = list(city_run.cities)
    assert rows == [location]
    assert browser.execute_script("return document.querySelectorAll('#city-map path').length") == 0  # drawn lazily
    view = json.loads(city_run.cities[(dataset, location)].file("city_view.json").read_text())
    browser.find_element("xpath", f"//table[@id='cities']//td[text()='{location}']").click()
    counts = browser.execute_script(
        "return [document.querySelectorAll('#city-layer-map path').length, document.querySelectorAll("
        "'#city-layer-gt path').length, document.querySelectorAll('#city-layer-paths path').length]")
    assert counts == [len(view["elements"]), len(view["gt"]), len(view["paths"])] and counts[0] > 0
    browser.find_element("id", "city-show-gt").click()
    assert browser.execute_script("return document.getElementById('city-layer-gt').style.display") == "none"
    before = browser.execute_script("return Array.prototype.map.call(document.querySelectorAll('.city-el'),"
                                    " function(p){return p.getAttribute('stroke');})")
    browser.find_element("id", "city-by-obs").click()
    after = browser.execute_script("return Array.prototype.map.call(document.querySelectorAll('.city-el'),"
                                   " function(p){return p.getAttribute('stroke');})")
    observed = [e["n"] for e in view["elements"]]
    expected = [["#f2b8a0", "#e3704a", "#b8321a", "#6e1206"][min(n, 4) - 1] for n in observed]
    assert after == expected and after != before
    box = browser.execute_script("return window.histrackmapCities.box()")
    browser.find_element("id", "city-zoom-in").click()
    zoomed = browser.execute_script("return window.histrackmapCities.box()")
    assert zoomed[2] == pytest.approx(box[2] / 1.5) and zoomed[3] == pytest.approx(box[3] / 1.5)
