"""The app's handlers without a browser: presets, save/load inside the workdir, download."""

from __future__ import annotations

import json

import pytest

from tests.browser.support import free_port
from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.server import Playground, wait_for


class FakeClient:
    """Stands in for a browser: records downloads and notifications."""

    def __init__(self):
        self.files: list[tuple[str, bytes]] = []
        self.notes: list[tuple[str, str]] = []

    def send_file_download(self, filename, content, save_immediately=False):
        self.files.append((filename, content))

    def add_notification(self, title, body, **_):
        self.notes.append((title, body))


def _settled(app) -> bool:
    with app.state.lock:
        return not app.state.pending and app.state.published.drawn_version == app.state.doc_version


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    doc = scenario_to_dict(load_bundled_scenario("default"))
    playground = Playground(doc, tmp_path_factory.mktemp("workdir"), port=free_port())
    assert wait_for(lambda: _settled(playground), 120.0)
    yield playground
    playground.stop()


def test_save_and_load_stay_inside_the_scenarios_folder(app):
    client = FakeClient()
    app.save_file("mine", client)
    saved = app.workdir / "scenarios" / "mine.json"
    assert json.loads(saved.read_text()) == app.state.document()
    assert client.notes[-1][0] == "Saved"
    for name in ("../evil", "/tmp/evil.json", "..\\evil"):
        app.save_file(name, client)
        assert client.notes[-1][0] == "Save failed"
    assert not (app.workdir / "evil.json").exists() and not (app.workdir.parent / "evil.json").exists()
    assert sorted(p.name for p in (app.workdir / "scenarios").iterdir()) == ["mine.json"]
    app.load_file("../autosave", client)
    assert client.notes[-1][0] == "Load failed"
    assert "saved" in app.shared_gui.saved.label.lower() and "mine.json" in app.shared_gui.saved.options


def test_load_replaces_the_scenario_for_everyone(app):
    client = FakeClient()
    other = scenario_to_dict(load_bundled_scenario("fig6_fov45"))
    (app.workdir / "scenarios" / "other.json").write_text(json.dumps(other))
    app.load_file("other", client)
    assert wait_for(lambda: app.state.document()["name"] == other["name"] and _settled(app), 120.0)
    assert app.state.published.plan.scenario.name == other["name"]
    app.preset("default")
    assert wait_for(lambda: app.state.document()["name"] == "default" and _settled(app), 120.0)


def test_a_broken_file_is_refused_with_its_field(app):
    client = FakeClient()
    bad = scenario_to_dict(load_bundled_scenario("default"))
    bad["pois"][0]["position"] = ["high", 0, 1]
    (app.workdir / "scenarios" / "bad.json").write_text(json.dumps(bad))
    before = app.state.document()
    app.load_file("bad", client)
    title, body = client.notes[-1]
    assert title == "Load failed" and "pois[0].position" in body
    assert app.state.document() == before


def test_download_sends_the_current_scenario_as_json(app):
    client = FakeClient()
    app.download(client)
    filename, content = client.files[-1]
    assert filename == "default.json"
    assert json.loads(content) == app.state.document()
