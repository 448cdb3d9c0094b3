"""``zslam certs --out DIR``: a test certificate authority and certificates for a TLS deployment,
and the Zenoh config that uses them (mutual TLS: the router proves who it is to the nodes, every
node to the router). For a lab or a test bench; a production deployment takes its certificates
from its own PKI and only the config's shape from here.

Written: ``ca.pem`` (the authority every party trusts), ``router.pem``/``router-key.pem`` (the
router's identity, valid for localhost, 127.0.0.1 and each ``--name``), ``node.pem``/
``node-key.pem`` (the nodes' client identity), and ``zenoh-tls.json5`` for
``--zenoh-config``. The CA's key is not kept: nothing more can be signed. Private keys are
created readable by their owner only.
"""

import datetime
import ipaddress
import json
import pathlib

from schemas.errors import ZslamError
from zslam.common import write_file


def _name(common_name: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "zslam"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _san(names):
    from cryptography import x509

    out = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return x509.SubjectAlternativeName(out)


def issue(out: pathlib.Path, names, days: int) -> dict[str, pathlib.Path]:
    """Create the CA and the router's and nodes' certificates in ``out``; returns the paths."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    now = datetime.datetime.now(datetime.UTC)
    valid = (now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days))
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(_name("zslam test CA")).issuer_name(_name("zslam test CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(valid[0]).not_valid_after(valid[1])
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                       crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    paths = {"ca": out / "ca.pem"}
    write_file(paths["ca"], ca.public_bytes(serialization.Encoding.PEM), private=False)
    for who, usage in (("router", ExtendedKeyUsageOID.SERVER_AUTH), ("node", ExtendedKeyUsageOID.CLIENT_AUTH)):
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name(f"zslam {who}")).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(valid[0]).not_valid_after(valid[1])
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
                .add_extension(_san(names if who == "router" else ["zslam-node"]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        paths[who] = out / f"{who}.pem"
        paths[f"{who}_key"] = out / f"{who}-key.pem"
        write_file(paths[who], cert.public_bytes(serialization.Encoding.PEM), private=False)
        write_file(paths[f"{who}_key"], key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                      serialization.NoEncryption()), private=True)
    return paths


def tls_config(paths: dict[str, pathlib.Path]) -> dict:
    """The Zenoh config (one for the router and every node) for mutual TLS with these files."""
    return {"scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": {
                "root_ca_certificate": str(paths["ca"].resolve()),
                "listen_certificate": str(paths["router"].resolve()),
                "listen_private_key": str(paths["router_key"].resolve()),
                "connect_certificate": str(paths["node"].resolve()),
                "connect_private_key": str(paths["node_key"].resolve()),
                "enable_mtls": True,
                "verify_name_on_connect": True}}}}


def add_arguments(parser) -> None:
    parser.description = ("Creates a test CA, the router's and the nodes' certificates and a Zenoh config for mutual "
                          "TLS in --out. Then: zslam router --listen tls/localhost:7447 --zenoh-config "
                          "DIR/zenoh-tls.json5, and zslam launch --connect tls/localhost:7447 --zenoh-config "
                          "DIR/zenoh-tls.json5.")
    parser.add_argument("--out", required=True, help="directory to write into (created)")
    parser.add_argument("--name", action="append", default=[], metavar="HOST",
                        help="a host name or IP address the router is reached at, besides localhost and 127.0.0.1 "
                             "(repeatable)")
    parser.add_argument("--days", type=int, default=365, help="validity in days (default 365)")


def run(args) -> int:
    if not 1 <= args.days <= 3650:
        raise ZslamError("--days must be 1..3650")
    try:
        import cryptography  # noqa: F401
    except ImportError:
        raise ZslamError("zslam certs needs the 'cryptography' package: pip install cryptography") from None
    out = pathlib.Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        paths = issue(out, ["localhost", "127.0.0.1", *args.name], args.days)
        config = out / "zenoh-tls.json5"
        config.write_text(json.dumps(tls_config(paths), indent=2) + "\n")
    except OSError as exc:
        raise ZslamError(f"cannot write into {out}: {exc.strerror}") from None
    for p in (*paths.values(), config):
        print(p)
    print(f"valid {args.days} days; the CA's key was not kept")
    return 0
