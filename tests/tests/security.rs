//! The network edge is secure by default and as configured: user/password authentication, TLS
//! (server and mutual, with certificates made here by `rcgen`) and the shipped access list
//! decide who receives what. An authorised client receives; a client with a wrong or missing
//! password or certificate receives nothing. All on loopback.

use endo_net::publisher::{PublishOptions, Publisher};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// One test at a time: each opens several sessions and feeds a publisher in real time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// What one client received in its window.
#[derive(Debug, Default, PartialEq)]
struct Received {
    opened: bool,
    poses: usize,
    images: usize,
}

/// Opens a client session with `json5`, subscribes to everything of `tower-1` and counts
/// poses and keyframe images for `window`. A session that cannot open receives nothing.
fn client(json5: &str, window: Duration) -> Received {
    let cfg = zenoh::Config::from_json5(json5).expect("client config parses");
    let session = match zenoh::open(cfg).wait() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("client session not opened: {e}");
            return Received::default();
        }
    };
    let sub = session.declare_subscriber("endo/tower-1/**").wait().expect("subscriber");
    let mut r = Received { opened: true, ..Received::default() };
    let end = Instant::now() + window;
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        match sub.recv_timeout(left) {
            Ok(Some(s)) if s.key_expr().as_str() == "endo/tower-1/pose" => r.poses += 1,
            Ok(Some(s)) if s.key_expr().as_str().contains("/keyframe/") => r.images += 1,
            Ok(Some(_)) => {}
            Ok(None) | Err(_) => break,
        }
    }
    let _ = session.close().wait();
    r
}

/// A publisher for `tower-1` with the zenoh configuration `json5`.
fn publisher(json5: &str) -> Publisher {
    let cfg = config::Config::default();
    let mut opts = PublishOptions::from_config(&cfg, 64 * 48 * 3).expect("defaults");
    opts.zenoh = endo_net::zenoh_config_from_str("test", json5).expect("appliance config parses");
    opts.zenoh_source = "test".into();
    Publisher::start(opts).expect("the publisher starts")
}

const WINDOW: Duration = Duration::from_secs(3);

fn client_json(endpoint: &str, extra: &str) -> String {
    format!(
        r#"{{ mode: "client", connect: {{ endpoints: ["{endpoint}"], timeout_ms: 2000 }},
             scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }}, {extra} }}"#
    )
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write");
    p
}

fn js(p: &Path) -> String {
    serde_json::to_string(&p.display().to_string()).expect("a path is a string")
}

#[test]
fn user_password_lets_the_right_user_in_and_nobody_else() {
    let _serial = serial();
    let tmp = tempfile::tempdir().expect("tempdir");
    let users = write(tmp.path(), "users.txt", "viewer:viewer-secret\n");
    let port = tests::free_port();
    let appliance = publisher(&format!(
        r#"{{ mode: "peer", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},
             scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
             transport: {{ auth: {{ usrpwd: {{ user: "tower", password: "tower-secret", dictionary_file: {} }} }} }} }}"#,
        js(&users)
    ));
    let _feed = tests::Feeder::start(&appliance);
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let auth = |user: &str, pass: &str| {
        format!(r#"transport: {{ auth: {{ usrpwd: {{ user: "{user}", password: "{pass}" }} }} }}"#)
    };

    let good = client(&client_json(&endpoint, &auth("viewer", "viewer-secret")), WINDOW);
    assert!(good.opened && good.poses > 10 && good.images > 0, "the authorised viewer receives: {good:?}");
    for (what, extra) in [
        ("a wrong password", auth("viewer", "guess")),
        ("an unknown user", auth("intruder", "viewer-secret")),
        ("no credentials", String::new()),
    ] {
        let r = client(&client_json(&endpoint, &extra), WINDOW);
        assert_eq!((r.poses, r.images), (0, 0), "{what}: {r:?}");
    }
    drop(_feed);
    appliance.finish(Duration::from_secs(1));
}

/// A CA and certificates signed by it, as PEM files in `dir`.
struct Pki {
    ca: PathBuf,
    tower: (PathBuf, PathBuf),
    viewer: (PathBuf, PathBuf),
}

fn pki(dir: &Path, prefix: &str) -> Pki {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, KeyPair};
    let ca_key = KeyPair::generate().expect("key");
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).expect("params");
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(DnType::CommonName, format!("{prefix} test CA"));
    let ca = rcgen::CertifiedIssuer::self_signed(ca_params, ca_key).expect("CA");
    let leaf = |name: &str, cn: &str| {
        let key = KeyPair::generate().expect("key");
        let mut p = CertificateParams::new(vec![name.to_string()]).expect("params");
        p.distinguished_name.push(DnType::CommonName, cn);
        let cert = p.signed_by(&key, &ca).expect("signed");
        (
            write(dir, &format!("{prefix}-{cn}.pem"), &cert.pem()),
            write(dir, &format!("{prefix}-{cn}.key"), &key.serialize_pem()),
        )
    };
    Pki {
        ca: write(dir, &format!("{prefix}-ca.pem"), &ca.pem()),
        tower: leaf("localhost", "tower-1"),
        viewer: leaf("viewer", "viewer"),
    }
}

fn tls_appliance(port: u16, pki: &Pki, mtls: bool) -> Publisher {
    publisher(&format!(
        r#"{{ mode: "peer", listen: {{ endpoints: ["tls/localhost:{port}"] }},
             scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
             transport: {{ link: {{ tls: {{ root_ca_certificate: {}, listen_certificate: {}, listen_private_key: {}, enable_mtls: {mtls} }} }} }} }}"#,
        js(&pki.ca),
        js(&pki.tower.0),
        js(&pki.tower.1)
    ))
}

fn tls_client(port: u16, ca: &Path, cert: Option<&(PathBuf, PathBuf)>, login: Option<(&str, &str)>) -> String {
    let own = cert.map_or(String::new(), |(c, k)| {
        format!(", enable_mtls: true, connect_certificate: {}, connect_private_key: {}", js(c), js(k))
    });
    let auth =
        login.map_or(String::new(), |(u, p)| format!(r#", auth: {{ usrpwd: {{ user: "{u}", password: "{p}" }} }}"#));
    client_json(
        &format!("tls/localhost:{port}"),
        &format!(
            "transport: {{ link: {{ tls: {{ root_ca_certificate: {}, verify_name_on_connect: true{own} }} }}{auth} }}",
            js(ca)
        ),
    )
}

#[test]
fn tls_serves_clients_that_trust_the_tower_and_mutual_tls_only_those_with_a_certificate() {
    let _serial = serial();
    let tmp = tempfile::tempdir().expect("tempdir");
    let good = pki(tmp.path(), "hospital");
    let rogue = pki(tmp.path(), "rogue");

    // Server TLS only: a client that trusts the CA receives; one that does not, nothing.
    let port = tests::free_port();
    let appliance = tls_appliance(port, &good, false);
    let feed = tests::Feeder::start(&appliance);
    let r = client(&tls_client(port, &good.ca, None, None), WINDOW);
    assert!(r.opened && r.poses > 10, "a client trusting the hospital CA receives: {r:?}");
    let r = client(&tls_client(port, &rogue.ca, None, None), WINDOW);
    assert_eq!((r.opened, r.poses), (false, 0), "a client that cannot verify the tower gets nothing: {r:?}");
    drop(feed);
    appliance.finish(Duration::from_secs(1));

    // Mutual TLS: only a client certificate signed by the CA gets in.
    let port = tests::free_port();
    let appliance = tls_appliance(port, &good, true);
    let feed = tests::Feeder::start(&appliance);
    let r = client(&tls_client(port, &good.ca, Some(&good.viewer), None), WINDOW);
    assert!(r.opened && r.poses > 10 && r.images > 0, "a client with a hospital certificate receives: {r:?}");
    for (what, cert) in [("no certificate", None), ("a certificate of another CA", Some(&rogue.viewer))] {
        let r = client(&tls_client(port, &good.ca, cert, None), WINDOW);
        assert_eq!((r.poses, r.images), (0, 0), "{what}: {r:?}");
    }
    drop(feed);
    appliance.finish(Duration::from_secs(1));
}

#[test]
fn the_shipped_access_list_gives_viewers_the_map_and_poses_but_never_keyframe_images() {
    let _serial = serial();
    let tmp = tempfile::tempdir().expect("tempdir");
    let pki = pki(tmp.path(), "hospital");
    let users = write(tmp.path(), "users.txt", "viewer:v-pass\nclinical:c-pass\n");
    let port = tests::free_port();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/zenoh/tls-server.json5");
    let mut z = endo_net::load_zenoh_config(&shipped).expect("the shipped file parses");
    for (key, value) in [
        ("listen/endpoints", format!(r#"["tls/localhost:{port}"]"#)),
        ("transport/link/tls/root_ca_certificate", js(&pki.ca)),
        ("transport/link/tls/listen_certificate", js(&pki.tower.0)),
        ("transport/link/tls/listen_private_key", js(&pki.tower.1)),
        ("transport/auth/usrpwd/dictionary_file", js(&users)),
    ] {
        endo_net::set_zenoh_key(&mut z, key, &value, "test").expect("override");
    }
    let cfg = config::Config::default();
    let mut opts = PublishOptions::from_config(&cfg, 64 * 48 * 3).expect("defaults");
    opts.zenoh = z;
    let appliance = Publisher::start(opts).expect("starts with the shipped access list");
    let _feed = tests::Feeder::start(&appliance);
    let login = |user: &str, pass: &str| tls_client(port, &pki.ca, Some(&pki.viewer), Some((user, pass)));
    let viewer = client(&login("viewer", "v-pass"), WINDOW);
    assert!(viewer.opened && viewer.poses > 10, "the viewer reads poses: {viewer:?}");
    assert_eq!(viewer.images, 0, "the viewer never receives keyframe images: {viewer:?}");
    let clinical = client(&login("clinical", "c-pass"), WINDOW);
    assert!(clinical.poses > 10 && clinical.images > 0, "the clinical user receives everything: {clinical:?}");
    drop(_feed);
    appliance.finish(Duration::from_secs(1));
}
