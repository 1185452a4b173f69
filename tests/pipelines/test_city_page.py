"""The report page's city view in a real browser (Debian's headless chromium through Selenium, as
test_report_page): the city table, the lazily drawn city map, its layers, colouring and zoom."""

from __future__ import annotations

import json

import numpy as np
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


def test_city_legend_scale_scene_names_and_hover_card(browser, city_run, tmp_path):
    browser.get(city_run.report.file(HTML_FILE).as_uri())
    [(dataset, location)] = list(city_run.cities)
    view = json.loads(city_run.cities[(dataset, location)].file("city_view.json").read_text())
    browser.find_element("xpath", f"//table[@id='cities']//td[text()='{location}']").click()
    legend = browser.find_element("id", "city-legend").text
    for label in ("ped crossing (fused)", "divider (fused)", "boundary (fused)", "GT (faint band", "scene path"):
        assert label in legend
    browser.find_element("id", "city-by-obs").click()  # the legend follows the colouring
    assert "observed by 1 scene" in browser.find_element("id", "city-legend").text
    assert "divider (fused)" not in browser.find_element("id", "city-legend").text
    # the scene names, one per path, at its first point
    names = browser.execute_script("return Array.prototype.map.call(document.querySelectorAll('.city-name'),"
                                   " function(t){return t.textContent;})")
    assert names == [p["scene"] for p in view["paths"]] == ["scene-0103", "scene-0916"]
    # the scale bar: a round length whose width in pixels is that length at the current zoom
    def bar() -> tuple[float, str, float]:
        return tuple(browser.execute_script(
            "var r=document.getElementById('city-map').getBoundingClientRect(), b=window.histrackmapCities.box();"
            "return [parseFloat(document.getElementById('city-scale-bar').style.width),"
            " document.getElementById('city-scale-label').textContent, Math.max(b[2]/r.width, b[3]/r.height)];"))
    width, label, metres_per_px = bar()
    metres = float(label.split()[0]) * (1000 if label.endswith("km") else 1)
    leading = metres / 10 ** np.floor(np.log10(metres))
    assert leading in (1.0, 2.0, 5.0) and width == pytest.approx(metres / metres_per_px, rel=1e-3)
    assert 48 <= width <= 120  # the largest 1-2-5 length not above 120 px is more than 120 / 2.5 px
    browser.find_element("id", "city-zoom-in").click()
    width2, label2, per_px2 = bar()
    assert per_px2 == pytest.approx(metres_per_px / 1.5, rel=1e-6) and width2 == pytest.approx(
        float(label2.split()[0]) * (1000 if label2.endswith("km") else 1) / per_px2, rel=1e-3)
    # hover cards: an element names its observing scenes, a path its scene
    element_card = browser.execute_script("return window.histrackmapCities.describe(document.querySelector('.city-el'))")
    first = view["elements"][0]
    assert f"element {first['id']}" in element_card
    assert "scenes: " + ", ".join(view["paths"][k]["scene"] for k in first["sc"]) in element_card
    path_card = browser.execute_script("return window.histrackmapCities.describe(document.querySelectorAll("
                                       "'.city-path')[1])")
    assert "scene scene-0916" in path_card and "folded 2 of 2" in path_card and f"{view['paths'][1]['f']} frames" in path_card
    browser.find_element("id", "city-by-obs").click()
    browser.find_element("id", "city-zoom-fit").click()
    browser.execute_script("document.getElementById('city-viewer').scrollIntoView()")
    from selenium.webdriver.common.action_chains import ActionChains

    ActionChains(browser).move_to_element(browser.find_elements("css selector", ".city-el")[0]).perform()
    assert browser.find_element("id", "card").is_displayed() and "scenes: scene-0103" in browser.find_element("id", "card").text
    browser.save_screenshot(str(tmp_path / "city_view.png"))  # looked at with the file view tool
