"""Security: endpoint policy, private sockets, PKI, mTLS + access control, and the attacks of
issue 10 run as separate processes against a running daemon + device pair (docs/security.md)."""

from __future__ import annotations

import os
import socket
import stat
import subprocess
import sys
import textwrap

import pytest

from claddaemon import pki
from claddaemon.security import (
    EndpointError,
    check_endpoints,
    check_private_dir,
    identity_from,
    parse_endpoint,
    runtime_dir,
)

PY = sys.executable

# ------------------------------------------------------------------ endpoints
WILDCARDS = ["tcp/0:7447", "tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/[::ffff:0.0.0.0]:7447", "tcp/::ffff:0.0.0.0:7447",
             "tcp/[0:0:0:0:0:0:0:0]:7447", "tcp/0x0:7447", "tcp/0.0:7447", "tcp/[::0.0.0.0]:7447", "tcp/:7447",
             "tls/0.0.0.0:7447", "tls/[::]:7447", "tcp/[2002::]:7447"]


@pytest.mark.parametrize("ep", WILDCARDS)
def test_every_spelling_of_a_wildcard_is_refused_with_or_without_tls(ep):
    for secure in (False, True):
        with pytest.raises(EndpointError, match="ALL interfaces"):
            check_endpoints([ep], secure=secure, what="listen", listen=True)


@pytest.mark.parametrize("ep", ["tcp/10.1.2.3:7447", "tcp/192.168.0.5:1", "tcp/example.org:7447",
                                "tcp/[fe80::1]:7447", "tcp/[::ffff:10.0.0.1]:7447"])
def test_plain_tcp_off_loopback_is_refused_and_tls_is_accepted_only_with_certificates(ep):
    with pytest.raises(EndpointError, match="not loopback"):
        check_endpoints([ep], secure=False, what="listen", listen=True)
    tls = "tls/" + ep.split("/", 1)[1]
    with pytest.raises(EndpointError, match="needs \\[security\\]"):
        check_endpoints([tls], secure=False, what="connect", listen=False)
    assert check_endpoints([tls], secure=True, what="connect", listen=False)[0].proto == "tls"
    with pytest.raises(EndpointError, match="every link is tls/"):
        check_endpoints([ep], secure=True, what="connect", listen=False)


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:7447", "tcp/127.1:7447", "tcp/[::1]:7447", "tcp/localhost:7447",
                                "tcp/[::ffff:127.0.0.1]:7447", "tcp/127.8.9.10:7447"])
def test_loopback_spellings_are_loopback(ep):
    assert parse_endpoint(ep).loopback


@pytest.mark.parametrize("ep", ["udp/127.0.0.1:7447", "quic/127.0.0.1:7447", "ws/127.0.0.1:1", "127.0.0.1:7447",
                                "tcp/127.0.0.1", "tcp/127.0.0.1:0", "tcp/127.0.0.1:7447#iface=eth0",
                                "tls/127.0.0.1:7447?x=1", "unixsock-stream/relative.sock", "tcp/224.0.0.1:7447"])
def test_malformed_or_unsupported_endpoints_are_refused(ep):
    with pytest.raises(EndpointError):
        parse_endpoint(ep)


def test_unix_socket_directory_must_be_private(tmp_path):
    d = tmp_path / "rt"
    assert runtime_dir(str(d)) == d and stat.S_IMODE(os.stat(d).st_mode) == 0o700
    os.chmod(d, 0o755)
    with pytest.raises(EndpointError, match="other users could connect"):
        check_endpoints([f"unixsock-stream/{d}/bed-x.sock"], secure=False, what="listen", listen=True)
    os.chmod(d, 0o700)
    link = tmp_path / "link"
    link.symlink_to(d)
    with pytest.raises(EndpointError, match="not a directory"):
        check_private_dir(link)
    assert check_endpoints([f"unixsock-stream/{d}/bed-x.sock"], secure=False, what="listen", listen=True)


@pytest.mark.skipif(os.geteuid() != 0, reason="acting as a second user needs root (setuid to nobody)")
def test_another_user_cannot_connect_to_the_private_socket(tmp_path):
    d = runtime_dir(str(tmp_path / "rt"))
    os.chmod(tmp_path, 0o755)
    path = d / "bed-x.sock"
    with socket.socket(socket.AF_UNIX) as srv:
        srv.bind(str(path))
        os.chmod(path, 0o777)  # even a world-writable socket: the 0700 directory keeps others out
        srv.listen(1)
        code = textwrap.dedent(f"""
            import os, socket
            os.setgid(65534); os.setuid(65534)
            try:
                socket.socket(socket.AF_UNIX).connect({str(path)!r})
                print("connected")
            except PermissionError:
                print("refused")
        """)
        r = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=30)
        assert r.stdout.strip() == "refused", r.stderr
        with socket.socket(socket.AF_UNIX) as c:  # the owner can
            c.connect(str(path))


# ------------------------------------------------------------------ PKI
@pytest.fixture(scope="module")
def pkidir(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki") / "ca"
    assert pki.main(["init", str(d)]) == 0
    for args in (["--role", "daemon", "--bed", "bedS"], ["--role", "device", "--bed", "bedS"],
                 ["--role", "device", "--bed", "other"], ["--role", "daemon", "--bed", "other"],
                 ["--role", "operator", "alice"], ["--role", "operator", "mallory"], ["--role", "station", "st1"]):
        assert pki.main(["issue", "--dir", str(d), *args]) == 0
    return d


def test_pki_identities_carry_role_and_bed_and_keys_are_private(pkidir):
    assert stat.S_IMODE(os.stat(pkidir).st_mode) == 0o700
    for stem, cn in (("daemon_bedS", "daemon:bedS"), ("device_bedS", "device:bedS"),
                     ("operator_alice", "operator:alice"), ("station_st1", "station:st1")):
        assert pki.common_name(pkidir / f"{stem}.pem") == cn
        assert stat.S_IMODE(os.stat(pkidir / f"{stem}.key").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(pkidir / "ca.key").st_mode) == 0o600
    assert pki.main(["init", str(pkidir)]) == 2  # never overwrite a CA
    assert pki.main(["issue", "--dir", str(pkidir), "--role", "daemon"]) == 2  # no bed
    assert pki.main(["issue", "--dir", str(pkidir), "--role", "operator", "a:b"]) == 2


def _sec(pkidir, stem, **kw):
    class S:
        ca = str(pkidir / "ca.pem")
        cert = str(pkidir / f"{stem}.pem")
        key = str(pkidir / f"{stem}.key")
        operators = kw.get("operators", ["alice"])
        stations = kw.get("stations", ["st1"])
        zenoh_config = ""
        runtime_dir = ""
    return S


def test_identity_refuses_partial_settings_and_readable_keys(pkidir, tmp_path):
    s = _sec(pkidir, "daemon_bedS")
    assert identity_from(s).cn == "daemon:bedS"
    s.key = ""
    with pytest.raises(EndpointError, match="missing: key"):
        identity_from(s)
    bad = tmp_path / "k.key"
    bad.write_bytes((pkidir / "daemon_bedS.key").read_bytes())
    os.chmod(bad, 0o644)
    s.key = str(bad)
    with pytest.raises(EndpointError, match="chmod 600"):
        identity_from(s)
