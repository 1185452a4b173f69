"""report.html in a real browser: Debian's headless chromium driven by Selenium through the system
chromedriver (nothing downloaded). The page comes from a real run of the DAG (two scenes), and a
two-dataset page from the same scene views for the dataset filter."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from histrackmap.predictors.simulate import noise_level
from histrackmap.tracking import TrackerConfig
from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.stages.common import DatasetRef
from pipelines.stages.evaluate import EvaluateConfig
from pipelines.stages.merge import MergeStageConfig
from pipelines.stages.predict import PredictConfig
from pipelines.stages.report import HTML_FILE, REPORT_FILE, ReportConfig

@pytest.fixture(scope="module")
def report(nuscenes_root, tmp_path_factory):
    """The report artifact of a real two-scene run (simulate, noise 2: misses and false positives)."""
    store = ArtifactStore(tmp_path_factory.mktemp("cache"))
    predict = PredictConfig("simulate", simulate=noise_level(2, emit_track_ids=False), tracker=TrackerConfig())
    plan = RunPlan(datasets=(DatasetRef("nuscenes", str(nuscenes_root), "mini_val"),), predict=predict,
                   merge=MergeStageConfig(), evaluate=EvaluateConfig(),
                   report=ReportConfig(predictor="simulate", splits=(("nuscenes", "mini_val"),)))
    result = run_plan(plan, store, SyncExecutor(), progress=False)
    assert result.ok, result.failures
    return result


def _open(browser, path: Path) -> None:
    browser.get(path.as_uri())


def _rows(browser) -> list[str]:
    return browser.execute_script(
        "return Array.prototype.map.call(document.querySelectorAll('#scenes tbody tr'),"
        " function(r){return r.style.display==='none'?null:r.cells[1].textContent;}).filter(function(x){return x!==null;});")


def _screenshot(browser, element) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(element.screenshot_as_png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return image


def test_page_is_self_contained_and_loads_offline(browser, report):
    page = report.report.file(HTML_FILE)
    text = page.read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", text)  # no script, style or image from elsewhere
    assert "@import" not in text and "fetch(" not in text
    _open(browser, page)
    assert browser.title.startswith("histrackmap report: nuscenes mini_val")
    assert browser.execute_script("return performance.getEntriesByType('resource').length") == 0
    assert browser.execute_script("return typeof window.histrackmapReport") == "object"  # the script ran


def test_scene_table_has_one_row_per_scene_and_sorts_by_gmap(browser, report):
    rows = pq.read_table(report.report.file(REPORT_FILE)).to_pylist()
    _open(browser, report.report.file(HTML_FILE))
    assert _rows(browser) == [r["scene_id"] for r in rows]
    assert len({r["GmAP"] for r in rows}) == len(rows)  # distinct, so the order is defined
    header = browser.find_element("xpath", "//table[@id='scenes']//th[text()='G-mAP']")
    header.click()  # numbers sort descending first
    assert _rows(browser) == [r["scene_id"] for r in sorted(rows, key=lambda r: -r["GmAP"])]
    header.click()
    assert _rows(browser) == [r["scene_id"] for r in sorted(rows, key=lambda r: r["GmAP"])]
    cells = browser.execute_script("return Array.prototype.map.call(document.querySelectorAll('#scenes tbody tr'),"
                                   " function(r){return r.cells[5].textContent;})")
    assert cells == [f"{100 * r['GmAP']:.1f}" for r in sorted(rows, key=lambda r: r["GmAP"])]


def test_a_scene_opens_lazily_and_the_gt_layer_toggles(browser, report, tmp_path):
    _open(browser, report.report.file(HTML_FILE))
    assert browser.execute_script("return document.querySelectorAll('#map path').length") == 0  # nothing drawn yet
    scene = report.scenes[0]
    view = json.loads(scene.refs["render"].file("scene_view.json").read_text())
    browser.find_element("xpath", f"//table[@id='scenes']//td[text()='{scene.scene.scene_id}']").click()
    counts = browser.execute_script(
        "return ['gt','pred','ego','marks'].map(function(n){"
        "return document.querySelectorAll('#layer-'+n+' path:not(.hit), #layer-'+n+' circle').length;})")
    assert counts[0] == sum(len(g["p"]) for g in view["gt"]) > 0
    assert counts[1] == len(view["pred"]) > 0
    assert counts[2] == 2  # the path and its start
    assert counts[3] == sum(p["st"] == "f" for p in view["pred"]) + sum(g["m"] is None for g in view["gt"])
    svg = browser.find_element("id", "map")
    with_gt = _screenshot(browser, svg)
    cv2.imwrite(str(tmp_path / "with_gt.png"), with_gt)
    # not blank: white background, and the class colours where the map is
    b, g, r = (with_gt[..., k].astype(int) for k in range(3))
    assert (with_gt < 250).any(axis=2).mean() > 0.01
    assert ((r > 150) & (g < 110) & (b < 110)).sum() > 50  # dividers
    assert ((g > 120) & (r < 110) & (b < 110)).sum() > 50  # boundaries
    browser.find_element("id", "show-gt").click()
    assert browser.execute_script("return document.getElementById('layer-gt').style.display") == "none"
    without_gt = _screenshot(browser, svg)
    changed = (np.abs(with_gt.astype(int) - without_gt.astype(int)).max(axis=2) > 30).sum()
    assert changed > 100  # the faint GT bands are gone
    browser.find_element("id", "show-gt").click()
    assert np.array_equal(_screenshot(browser, svg), with_gt)
    # zoom and pan change the view box; "fit" brings the whole scene back
    box = lambda: [float(v) for v in svg.get_dom_attribute("viewBox").split()]  # noqa: E731
    home = box()
    browser.find_element("id", "zoom-in").click()
    assert box()[2] == pytest.approx(home[2] / 1.5) and box()[3] == pytest.approx(home[3] / 1.5)
    from selenium.webdriver.common.action_chains import ActionChains

    ActionChains(browser).move_to_element(svg).click_and_hold().move_by_offset(60, 0).release().perform()
    assert box()[0] < home[0] + (home[2] - home[2] / 1.5) / 2 - 1  # dragged right: the view moved left
    browser.find_element("id", "zoom-fit").click()
    assert box() == pytest.approx(home)


def test_hover_names_the_element_and_its_match(browser, report):
    from selenium.webdriver.common.action_chains import ActionChains

    _open(browser, report.report.file(HTML_FILE))
    scene = report.scenes[0]
    view = json.loads(scene.refs["render"].file("scene_view.json").read_text())
    browser.find_element("xpath", f"//table[@id='scenes']//td[text()='{scene.scene.scene_id}']").click()
    browser.find_element("id", "show-gt").click()  # hover the predictions only
    browser.find_element("id", "show-marks").click()
    # a matched line's midpoint where no other line is drawn on top of it (elements cross in the map)
    for k in (i for i, p in enumerate(view["pred"]) if p["st"] == "m" and p["c"] != 0):
        path = browser.find_element("css selector", f"#layer-pred path[data-k='{k}']:not(.hit)")
        point, on_top = browser.execute_script(
            "var p=arguments[0], l=p.getTotalLength(), q=p.getPointAtLength(l/2), m=p.getScreenCTM();"
            "var x=q.x*m.a+q.y*m.c+m.e, y=q.x*m.b+q.y*m.d+m.f, r=document.getElementById('map').getBoundingClientRect();"
            "var e=document.elementFromPoint(x, y);"
            "return [[x-r.left-r.width/2, y-r.top-r.height/2], e ? e.getAttribute('data-k') : null];", path)
        if on_top == str(k):
            break
    else:
        pytest.fail("no matched prediction line is on top at its midpoint")
    ActionChains(browser).move_to_element_with_offset(browser.find_element("id", "map"), int(point[0]),
                                                      int(point[1])).perform()
    card = browser.find_element("id", "card")
    text = card.text
    assert card.is_displayed()
    pred = view["pred"][k]
    assert f"instance {pred['i']}" in text and "matched" in text
    assert f"frames {pred['f'][0]}-{pred['f'][1]} ({pred['n']})" in text
    assert "matched GT: " + ", ".join(str(g) for g in pred["g"]) in text


def test_dataset_filter_and_many_scenes(browser, report, tmp_path):
    """A page of 1,000 scenes (the run's two views repeated under two dataset names) loads with no
    map drawn; the filter shows one dataset; opening a scene draws that scene only."""
    from histrackmap.viz.report_page import write_report_page

    rows = pq.read_table(report.report.file(REPORT_FILE)).to_pylist()
    views = [s.refs["render"].file("scene_view.json").read_text() for s in report.scenes]
    many_rows, many_views = [], []
    for n in range(1000):
        row = dict(rows[n % 2], scene_id=f"scene-{n:04d}", dataset="av2" if n % 4 == 0 else "nuscenes")
        many_rows.append(row)
        many_views.append(views[n % 2])
    summary = json.loads(report.report.file("summary.json").read_text())
    page = write_report_page(tmp_path / "many.html", title="many", note="", summary=summary, rows=many_rows,
                             views=many_views)
    _open(browser, page)
    assert len(_rows(browser)) == 1000
    assert browser.execute_script("return document.querySelectorAll('#map *').length") == 0
    from selenium.webdriver.support.ui import Select

    Select(browser.find_element("id", "dataset")).select_by_value("av2")
    shown = _rows(browser)
    assert len(shown) == 250 and shown[:2] == ["scene-0000", "scene-0004"]
    assert browser.find_element("id", "shown").text == "250"
    browser.find_element("xpath", "//table[@id='scenes']//td[text()='scene-0004']").click()
    view = json.loads(views[0])
    assert browser.execute_script("return document.querySelectorAll('#layer-pred path:not(.hit)').length") == len(view["pred"])
    assert browser.find_element("id", "scene-title").text == "av2 scene-0004"
