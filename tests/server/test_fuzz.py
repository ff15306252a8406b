from __future__ import annotations

import tempfile
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from fastapi.testclient import TestClient

from server.app import create_app
from server.db import Database, make_engine
from server.settings import Settings
from tests.conftest import fresh_database_url
from tests.server.conftest import Api, auth

from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance, response_schema_conformance, status_code_conformance)

CHECKS = [not_a_server_error]

_tmp = tempfile.mkdtemp()
SPEC_APP = create_app(Settings(database_url=f"sqlite:///{_tmp}/spec.sqlite3", media_dir=f"{_tmp}/media"))
schema = schemathesis.openapi.from_asgi("/openapi.json", SPEC_APP).include(path_regex="^/api/v1/")

@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def world(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(f"fuzz-{request.param}")
    url = fresh_database_url(request, request.param, tmp)
    database = Database(make_engine(url, pool_size=4))
    s = Settings(database_url=url, media_dir=tmp / "media", max_video_bytes=64 * 1024, auth_cache_s=0)
    app = create_app(s, database=database)
    with TestClient(app) as client:
        api = Api(client, database)
        run = api.create_run()
        api.ready_batch(run["id"], 3)
        yield api
    database.dispose()


@schema.parametrize()
@settings(max_examples=20, derandomize=True, deadline=None, database=None, suppress_health_check=list(HealthCheck))
def test_fuzz(case, world):
    case.call_and_validate(headers=auth(world.admin), checks=CHECKS, app=world.client.app)
