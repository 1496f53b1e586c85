"""TLS, mutual TLS and the shipped access-control policy, with real zenoh processes on loopback.

The router is embedded in the test process (``EmbeddedRouter`` on ``tls/127.0.0.1:PORT``);
the subscriber and every publisher are separate client processes. Certificates are made
fresh in ``tmp_path`` by ``hit-edge certs`` (``transports.certs``). What is checked is what
arrives at the subscriber: a client the router must refuse (no certificate, a certificate of
another CA) or a client the policy does not allow (valid certificate, wrong name) gets 0
samples through; an allowed one gets all of them through. Every process has a deadline.
"""
from __future__ import annotations

import json
import stat
import subprocess
import sys
import textwrap

import pytest

from hit import paths
from hit.errors import ConfigError
from process_helpers import kill_all

pytest.importorskip("cryptography")
pytest.importorskip("zenoh")

from transports.acl import check_policy, load_policy, writers  # noqa: E402
from transports.certs import common_name, make_certs  # noqa: E402
from transports.zenoh_io import (EmbeddedRouter, TlsFiles, ZenohConfig, build_config,  # noqa: E402
                                 check_endpoint)

N = 20

_TLS_ARGS = """
    def tls_from(ca, cert, key, mtls):
        return TlsFiles(ca, None if cert == "-" else cert, None if key == "-" else key, mtls=mtls == "1")
"""

# argv: endpoint ca cert key mtls expected_n key... ; prints "ready", then one JSON {key: count}
SUBSCRIBER = textwrap.dedent("""
    import json, sys, threading, time
    from collections import Counter
    from transports.zenoh_io import TlsFiles, ZenohConfig, open_session
""" + _TLS_ARGS + """
    endpoint, ca, cert, key, mtls, n = sys.argv[1:7]
    keys, n = sys.argv[7:], int(n)
    lock, counts = threading.Lock(), Counter()
    def on_sample(s):
        with lock:
            counts[str(s.key_expr)] += 1
    cfg = ZenohConfig(mode="client", connect=(endpoint,), listen=(), tls=tls_from(ca, cert, key, mtls))
    with open_session(cfg) as session:
        subs = [session.declare_subscriber(k, on_sample) for k in keys]
        print("ready", flush=True)
        t_end = time.monotonic() + 60.0
        while time.monotonic() < t_end:
            with lock:
                if sum(counts.values()) >= n:
                    break
            time.sleep(0.01)
        time.sleep(1.0)          # anything that was going to leak through has time to arrive
        with lock:
            out = dict(counts)
        for s in subs:
            s.undeclare()
    print(json.dumps(out), flush=True)
""")

# argv: endpoint ca cert key mtls n key... ; prints one JSON {"opened": bool, "matched": bool, "error": str}
PUBLISHER = textwrap.dedent("""
    import json, sys, time
    from hit.errors import TransportUnavailable
    from transports.zenoh_io import TlsFiles, ZenohConfig, open_session
""" + _TLS_ARGS + """
    endpoint, ca, cert, key, mtls, n = sys.argv[1:7]
    keys, n = sys.argv[7:], int(n)
    cfg = ZenohConfig(mode="client", connect=(endpoint,), listen=(), connect_timeout_ms=2000,
                      tls=tls_from(ca, cert, key, mtls))
    try:
        session = open_session(cfg)
    except TransportUnavailable as exc:
        print(json.dumps({"opened": False, "matched": False, "error": str(exc)}), flush=True)
        sys.exit(0)
    with session:
        pubs = [session.declare_publisher(k) for k in keys]
        t_end = time.monotonic() + 10.0
        while time.monotonic() < t_end and not all(p.matching_status.matching for p in pubs):
            time.sleep(0.01)
        matched = all(p.matching_status.matching for p in pubs)
        for i in range(n):
            for p in pubs:
                p.put(b"%d" % i)
            time.sleep(0.002)
        time.sleep(0.5)
        for p in pubs:
            p.undeclare()
    print(json.dumps({"opened": True, "matched": matched, "error": ""}), flush=True)
""")


def _args(ep, tls: TlsFiles) -> list[str]:
    return [ep, tls.ca, tls.cert or "-", tls.key or "-", "1" if tls.mtls else "0"]


def _publish(ep, tls: TlsFiles, keys: list[str], n: int = N) -> dict:
    out = subprocess.run([sys.executable, "-c", PUBLISHER, *_args(ep, tls), str(n), *keys], capture_output=True,
                         text=True, cwd=paths.REPO_ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _received(ep, sub_tls: TlsFiles, sub_keys: list[str], expected: int, publishers) -> dict:
    """Start the subscriber process, run ``publishers`` (a list of (tls, keys)) one after the
    other, return (the subscriber's per-key counts, the publishers' reports)."""
    sub = None
    try:
        sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, *_args(ep, sub_tls), str(expected), *sub_keys],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=paths.REPO_ROOT)
        assert sub.stdout.readline().strip() == "ready", sub.stderr.read()
        reports = [_publish(ep, tls, keys) for tls, keys in publishers]
        out, err = sub.communicate(timeout=90)
    finally:
        kill_all(sub)
    assert sub.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1]), reports


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A CA with router + perception / hit-edge / planner certificates, and a second CA (the
    attacker's) with its own 'perception' certificate."""
    root = tmp_path_factory.mktemp("pki")
    good = make_certs(root / "good", ("perception", "hit-edge", "planner"))
    evil = make_certs(root / "evil", ("perception",), new_ca=True)
    return good, evil


def _client(good, name, mtls=True) -> TlsFiles:
    pair = good.clients[name]
    return TlsFiles(str(good.ca.cert), str(pair.cert), str(pair.key), mtls=mtls)


def _router_tls(good, mtls=True) -> TlsFiles:
    return TlsFiles(str(good.ca.cert), str(good.router.cert), str(good.router.key), mtls=mtls)


# ---- certificates -------------------------------------------------------------------------

def test_certs_cli_writes_ca_router_and_named_clients_keys_0600(tmp_path):
    from hit.cli import main
    assert main(["certs", "--out", str(tmp_path), "--client", "perception", "--client", "hit-edge"]) == 0
    for stem in ("ca", "router", "perception", "hit-edge"):
        assert (tmp_path / f"{stem}.pem").is_file()
        assert stat.S_IMODE((tmp_path / f"{stem}-key.pem").stat().st_mode) == 0o600
    assert common_name(tmp_path / "perception.pem") == "perception"
    assert common_name(tmp_path / "hit-edge.pem") == "hit-edge"
    from cryptography import x509
    router = x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "::1"}
    assert san.get_values_for_type(x509.DNSName) == ["localhost"]
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    router.verify_directly_issued_by(ca)
    # a second run reuses the CA, so a client added later is trusted by the same router
    ca_before = (tmp_path / "ca.pem").read_bytes()
    assert main(["certs", "--out", str(tmp_path), "--client", "planner"]) == 0
    assert (tmp_path / "ca.pem").read_bytes() == ca_before
    x509.load_pem_x509_certificate((tmp_path / "planner.pem").read_bytes()).verify_directly_issued_by(ca)


def test_certs_refuses_bad_client_names(tmp_path):
    for name in ("a/b", "", "router", "-x"):
        with pytest.raises(ConfigError, match="client name"):
            make_certs(tmp_path, (name,))


def test_private_keys_are_not_committed():
    out = subprocess.run(["git", "ls-files", "*-key.pem", "*.key"], cwd=paths.REPO_ROOT, capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == ""
    ignored = subprocess.run(["git", "check-ignore", "-q", "certs/x-key.pem"], cwd=paths.REPO_ROOT)
    assert ignored.returncode == 0, ".gitignore must keep *-key.pem out of the repository"


# ---- config ---------------------------------------------------------------------------------

def test_tls_endpoints_are_loopback_only():
    assert check_endpoint("tls/127.0.0.1:7447") == "tls/127.0.0.1:7447"
    assert check_endpoint("tls/[::1]:7447") == "tls/[::1]:7447"
    for bad in ("tls/0.0.0.0:7447", "tls/localhost:7447", "tls/10.0.0.1:7447", "quic/127.0.0.1:7447",
                "tls/127.0.0.1:99999"):
        with pytest.raises(ConfigError, match="only loopback"):
            check_endpoint(bad)


def test_tls_config_rules(tmp_path):
    ca, crt, key = str(tmp_path / "ca.pem"), str(tmp_path / "c.pem"), str(tmp_path / "c-key.pem")
    with pytest.raises(ConfigError, match=r"^ZenohConfig\.tls=None: endpoints .* need the TLS files"):
        ZenohConfig(connect=("tls/127.0.0.1:7447",))
    with pytest.raises(ConfigError, match=r"^ZenohConfig\.tls=.*no endpoint is 'tls/"):
        ZenohConfig(connect=("tcp/127.0.0.1:7447",), tls=TlsFiles(ca))
    with pytest.raises(ConfigError, match=r"^TlsFiles\.key=None: cert and key come together"):
        TlsFiles(ca, crt)
    with pytest.raises(ConfigError, match=r"^TlsFiles\.mtls='yes': must be one of \(False, True\)"):
        TlsFiles(ca, crt, key, mtls="yes")
    with pytest.raises(ConfigError, match="needs this node's cert and key"):
        ZenohConfig(mode="client", connect=("tls/127.0.0.1:7447",), tls=TlsFiles(ca, mtls=True))
    with pytest.raises(ConfigError, match="listen endpoint needs this node's cert and key"):
        ZenohConfig(mode="router", connect=(), listen=("tls/127.0.0.1:7447",), tls=TlsFiles(ca))
    with pytest.raises(ConfigError, match="plain endpoints"):
        ZenohConfig(mode="router", connect=(), listen=("tls/127.0.0.1:7447", "tcp/127.0.0.1:7448"),
                    tls=TlsFiles(ca, crt, key, mtls=True))
    with pytest.raises(ConfigError, match="enforced by the router"):
        ZenohConfig(mode="client", access_control={"enabled": True})


def test_build_config_writes_zenoh_tls_keys(pki):
    good, _ = pki
    z = build_config(ZenohConfig(mode="client", connect=("tls/127.0.0.1:7447",), tls=_client(good, "perception")))
    tls = json.loads(z.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == str(good.ca.cert)
    assert tls["connect_certificate"] == str(good.clients["perception"].cert)
    assert tls["connect_private_key"] == str(good.clients["perception"].key)
    assert tls["enable_mtls"] is True and tls["listen_certificate"] is None
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    r = build_config(ZenohConfig(mode="router", connect=(), listen=("tls/127.0.0.1:7447",), tls=_router_tls(good),
                                 access_control=load_policy()))
    rt = json.loads(r.get_json("transport/link/tls"))
    assert rt["listen_certificate"] == str(good.router.cert) and rt["connect_certificate"] is None
    assert json.loads(r.get_json("access_control/enabled")) is True


def test_missing_tls_file_is_named(tmp_path):
    cfg = ZenohConfig(mode="client", connect=("tls/127.0.0.1:7447",), tls=TlsFiles(str(tmp_path / "nope.pem")))
    with pytest.raises(ConfigError, match=r"nope\.pem.*no such file"):
        build_config(cfg)


# ---- the shipped policy -------------------------------------------------------------------

def test_shipped_policy_names_who_may_put():
    pol = load_policy()
    assert pol["enabled"] is True and pol["default_permission"] == "deny"
    assert writers(pol, "hit/tracks") == {"perception"}
    assert writers(pol, "hit/predictions") == {"hit-edge"}
    assert writers(pol, "hit/diagnostics") == {"hit-edge"}
    assert paths.ACL_POLICY.is_file()


def test_check_policy_refuses_permissive_or_dangling():
    pol = load_policy()
    with pytest.raises(ConfigError, match="default_permission"):
        check_policy({**pol, "default_permission": "allow"})
    with pytest.raises(ConfigError, match="enabled is not true"):
        check_policy({**pol, "enabled": False})
    with pytest.raises(ConfigError, match="names rule 'nope'"):
        check_policy({**pol, "policies": [{"rules": ["nope"], "subjects": ["anyone"]}]})


# ---- real processes: TLS / mTLS -----------------------------------------------------------

def test_plain_tls_router_carries_samples(pki):
    """Server-authenticated TLS (no client certificates): the link works end to end."""
    good, _ = pki
    tls = TlsFiles(str(good.ca.cert))
    with EmbeddedRouter(tls=_router_tls(good, mtls=False)) as router:
        assert router.endpoint.startswith("tls/127.0.0.1:")
        counts, reports = _received(router.endpoint, tls, ["hit/tracks/**"], N, [(tls, ["hit/tracks/a"])])
    assert reports[0]["opened"] and reports[0]["matched"]
    assert counts == {"hit/tracks/a": N}


def test_mtls_router_refuses_clients_without_a_valid_certificate(pki):
    good, evil = pki
    no_cert = TlsFiles(str(good.ca.cert))                         # trusts the router, offers nothing
    other_ca = TlsFiles(str(good.ca.cert), str(evil.clients["perception"].cert),
                        str(evil.clients["perception"].key), mtls=True)   # a 'perception' cert of another CA
    with EmbeddedRouter(tls=_router_tls(good)) as router:
        counts, reports = _received(router.endpoint, _client(good, "planner"), ["hit/tracks/**"], N,
                                    [(no_cert, ["hit/tracks/nocert"]), (other_ca, ["hit/tracks/evil"]),
                                     (_client(good, "perception"), ["hit/tracks/good"])])
    bad_no_cert, bad_other, ok = reports
    assert not bad_no_cert["opened"] and not bad_other["opened"], reports
    assert ok["opened"] and ok["matched"], ok
    assert counts.get("hit/tracks/nocert", 0) == 0 and counts.get("hit/tracks/evil", 0) == 0
    assert counts == {"hit/tracks/good": N}


# ---- real processes: the shipped ACL policy -----------------------------------------------

def test_acl_lets_only_the_named_clients_put(pki):
    """A planner with a valid certificate (authenticated, not authorized) puts fake tracks and
    fake predictions: 0 arrive. perception's tracks and hit-edge's predictions / diagnostics
    all arrive. hit-edge cannot put tracks, perception cannot put predictions."""
    good, _ = pki
    keys = ["hit/tracks/**", "hit/predictions/**", "hit/diagnostics/**"]
    with EmbeddedRouter(tls=_router_tls(good), access_control=load_policy()) as router:
        counts, reports = _received(
            router.endpoint, _client(good, "planner"), keys, 3 * N,
            [(_client(good, "planner"), ["hit/tracks/fake", "hit/predictions/fake"]),
             (_client(good, "hit-edge"), ["hit/tracks/edge-fake"]),
             (_client(good, "perception"), ["hit/predictions/perception-fake"]),
             (_client(good, "perception"), ["hit/tracks/cam"]),
             (_client(good, "hit-edge"), ["hit/predictions/cam", "hit/diagnostics/hit-edge"])])
    assert all(r["opened"] for r in reports), reports
    assert reports[0]["matched"], "the subscriber is visible to an unauthorized publisher (subscribing is allowed)"
    for leaked in ("hit/tracks/fake", "hit/predictions/fake", "hit/tracks/edge-fake", "hit/predictions/perception-fake"):
        assert counts.get(leaked, 0) == 0, (leaked, counts)
    assert counts == {"hit/tracks/cam": N, "hit/predictions/cam": N, "hit/diagnostics/hit-edge": N}


# ---- the demo, secured --------------------------------------------------------------------

def test_demo_secure_runs_over_mtls_with_the_shipped_policy(tmp_path):
    """`hit-edge demo --secure`: certificates in OUT/certs, router on tls/ with mTLS and the
    shipped policy; publisher (perception) and runtime (hit-edge) are authorized, so every
    frame's answer still arrives."""
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "hit.cli", "demo", "--start", "420", "--duration", "10", "--speed",
                           "5", "--secure", "--out", str(out)], capture_output=True, text=True, cwd=paths.REPO_ROOT,
                          timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["secure"] == f"TLS (mTLS) + ACL policy {paths.ACL_POLICY}"
    assert f"secure: TLS (mTLS) + ACL policy {paths.ACL_POLICY}" in proc.stdout
    assert "router tls/127.0.0.1:" in proc.stdout
    assert summary["frames answered"] > 0 and summary["id mismatches"] == 0
    assert summary["frames published"] == summary["frames seen by the subscriber"]
    for stem in ("ca", "router", "perception", "hit-edge", "demo-watch"):
        assert stat.S_IMODE((out / "certs" / f"{stem}-key.pem").stat().st_mode) == 0o600
