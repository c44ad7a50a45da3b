"""docker-compose.yml is valid (checked by Debian's docker-compose, which needs no engine) and says what we run."""

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


NEEDS_COMPOSE = pytest.mark.skipif(shutil.which("docker-compose") is None and os.environ.get("CI") != "true",
                                   reason="docker-compose (Debian package) is not installed; CI installs it")
#: The passwords the compose file requires, as an operator would set them.
PASSWORDS = {"WQE_DB_PASSWORD": "owner-pw-for-test", "WQE_DASHBOARD_PASSWORD": "dashboard-pw-for-test"}


def compose_config(path, env, *extra):
    """``docker-compose -f PATH config EXTRA`` with exactly the variables ``env`` (and PATH) set."""
    clean = {k: v for k, v in os.environ.items() if k not in PASSWORDS}
    return subprocess.run(["docker-compose", "-f", str(path), "config", *extra], capture_output=True, text=True,
                          timeout=60, env={**clean, **env}, cwd=Path(path).parent)


def compose():
    """The compose file, parsed."""
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


@NEEDS_COMPOSE
def test_compose_file_is_valid_and_has_the_services():
    out = compose_config(ROOT / "docker-compose.yml", PASSWORDS)
    assert out.returncode == 0, out.stderr
    for needle in ("postgres:15", "worker", "dashboard", "migrate", "--forever", "127.0.0.1:8000:8000",
                   *PASSWORDS.values()):
        assert needle in out.stdout
    bad = ROOT / "docker-compose.yml"
    broken = bad.read_text().replace("services:", "servicez:")
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / "wqe-broken-compose.yml"
    tmp.write_text(broken)
    assert compose_config(tmp, PASSWORDS, "-q").returncode != 0


@NEEDS_COMPOSE
@pytest.mark.parametrize("missing", sorted(PASSWORDS))
def test_compose_needs_each_password_set(missing):
    out = compose_config(ROOT / "docker-compose.yml", {k: v for k, v in PASSWORDS.items() if k != missing}, "-q")
    assert out.returncode != 0 and f"set {missing}" in out.stderr, out.stderr


def test_compose_names_no_literal_password_and_the_dashboard_is_not_the_owner():
    from sqlalchemy.engine import make_url

    services = compose()["services"]
    owner = services["db"]["environment"]["POSTGRES_USER"]
    for name, service in services.items():
        for key, value in service.get("environment", {}).items():
            if "PASSWORD" in key:  # (POSTGRES_PASSWORD, PGPASSWORD, WQE_DASHBOARD_PASSWORD)
                assert re.fullmatch(r"\$\{WQE_\w+_PASSWORD:\?[^}]+\}", str(value)), (name, key, value)
            if key == "WQE_DB":
                assert make_url(value).password is None, (name, value)  # in PGPASSWORD, from the variable
    urls = {name: make_url(s["environment"]["WQE_DB"]) for name, s in services.items() if "WQE_DB" in s["environment"]}
    assert urls["dashboard"].username != owner
    assert urls["migrate"].username == urls["worker"].username == owner
    assert services["db"]["environment"]["WQE_DASHBOARD_USER"] == urls["dashboard"].username
    assert "./docker/initdb:/docker-entrypoint-initdb.d:ro" in services["db"]["volumes"]


def test_every_image_is_pinned_and_the_image_runs_as_a_user():
    tags = [s["image"] for s in compose()["services"].values() if "image" in s]
    tags += re.findall(r"^FROM\s+(\S+)", (ROOT / "Dockerfile").read_text(), re.M)
    assert tags
    for tag in tags:
        _, _, version = tag.partition(":")
        assert version and "latest" not in version and re.match(r"\d+\.\d+", version), tag  # a minor version at least
    users = re.findall(r"^USER\s+(\S+)", (ROOT / "Dockerfile").read_text(), re.M)
    assert users and users[-1] not in ("root", "0", "0:0"), users  # the last USER is what the container runs as


def test_the_init_script_runs_the_role_sql_with_the_compose_variables():
    script = (ROOT / "docker" / "initdb" / "10-dashboard-role.sh").read_text()
    assert os.access(ROOT / "docker" / "initdb" / "10-dashboard-role.sh", os.X_OK)
    for var in ("owner=", "dbname=", "dashboard=", "dashboard_password=", "dashboard-role.psql"):
        assert var in script
    # The entrypoint runs *.sql files itself: the role's SQL (psql variables) must not be one of them.
    assert not list((ROOT / "docker" / "initdb").glob("*.sql"))


def test_dockerfile_installs_the_package_with_cpu_torch():
    text = (ROOT / "Dockerfile").read_text()
    assert "whl/cpu" in text and "pip install ." in text and 'ENTRYPOINT ["platform"]' in text


def test_the_dashboard_role_may_read_everything_and_write_nothing(pg_url):
    # The role SQL the postgres image runs at its first start, run here by psql the same way, in a fresh database.
    import uuid

    from fastapi.testclient import TestClient
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ProgrammingError

    from helpers import new_study, tiny_spec
    from wqe.store.engine import check_schema, make_engine
    from wqe.web.app import create_app

    if shutil.which("psql") is None:
        pytest.skip("psql is not installed")
    owner_url = make_url(pg_url)
    role, db = f"wqe_dash_{uuid.uuid4().hex[:8]}", owner_url.database
    owner = create_engine(owner_url)
    with owner.begin() as c:  # a table that exists before the role (the grant covers it) ...
        c.execute(text("CREATE TABLE early (x integer)"))
        c.execute(text("INSERT INTO early VALUES (1)"))
    out = subprocess.run(["psql", "--no-psqlrc", "-h", owner_url.host, "-p", str(owner_url.port), "-U",
                          owner_url.username, "-d", db, "-v", f"owner={owner_url.username}", "-v", f"dbname={db}",
                          "-v", f"dashboard={role}", "-v", "dashboard_password=pw",
                          "-f", str(ROOT / "docker" / "initdb" / "dashboard-role.psql")],
                         capture_output=True, text=True, timeout=60)
    try:
        assert out.returncode == 0, out.stderr
        new_study(pg_url, tiny_spec(runs=1, steps=200), "s")  # ... and the tables created after it (default privileges)
        reader_url = owner_url.set(username=role)
        reader = create_engine(reader_url)
        with reader.connect() as c:
            assert c.execute(text("SELECT x FROM early")).scalar() == 1
            assert c.execute(text("SELECT name FROM wqe_studies")).scalars().all() == ["s"]
        for sql in ("INSERT INTO early VALUES (2)", "UPDATE wqe_studies SET name = 'x'", "DELETE FROM runs",
                    "CREATE TABLE mine (x integer)"):
            with reader.connect() as c:  # even after turning the session's read-only default off
                c.execute(text("SET SESSION CHARACTERISTICS AS TRANSACTION READ WRITE"))
                c.commit()
                with pytest.raises(ProgrammingError, match="permission denied"):
                    c.execute(text(sql))
        reader.dispose()
        # What the dashboard does, as that role: its schema check and its API.
        check_schema(make_engine(reader_url.render_as_string(hide_password=False), read_only=True))
        client = TestClient(create_app(reader_url.render_as_string(hide_password=False)), base_url="http://localhost")
        assert [s["name"] for s in client.get("/api/studies").json()] == ["s"]
        with owner.connect() as c:
            assert c.execute(text("SELECT count(*) FROM early")).scalar() == 1
            assert c.execute(text("SELECT name FROM wqe_studies")).scalars().all() == ["s"]
    finally:
        with owner.begin() as c:  # the role's privileges here and on the database, then the role (cluster-wide)
            c.execute(text(f'DROP OWNED BY "{role}"'))
            c.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE usename = '{role}'"))
            c.execute(text(f'DROP ROLE IF EXISTS "{role}"'))
        owner.dispose()
