//! The library's zenoh subscriber in a process of its own, so that a test can freeze it
//! (SIGSTOP) and kill it (SIGKILL) like a crashed or hung client on the network.
//!
//! Usage: `subscriber-process ENDPOINT OUT_DIR [SO_RCVBUF_BYTES]`; runs for at most 120 s.
#![forbid(unsafe_code)]

use endo_net::{set_zenoh_key, subscriber};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

fn main() -> std::process::ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let (Some(endpoint), Some(out)) = (args.get(1), args.get(2)) else {
        eprintln!("usage: subscriber-process ENDPOINT OUT_DIR [SO_RCVBUF_BYTES]");
        return std::process::ExitCode::from(2);
    };
    let run = || -> Result<(), endo_net::NetError> {
        let mut zenoh = subscriber::connect_config(std::slice::from_ref(endpoint))?;
        if let Some(rcvbuf) = args.get(3) {
            set_zenoh_key(&mut zenoh, "transport/link/tcp/so_rcvbuf", rcvbuf, "so_rcvbuf")?;
        }
        let opts = subscriber::SubscribeOptions {
            zenoh,
            device: "*".into(),
            out: out.into(),
            seconds: Some(120.0),
            until_gone: true,
            keyframes: true,
            progress_s: 0.0,
        };
        let r = subscriber::run(opts, Arc::new(AtomicBool::new(false)))?;
        println!("{}", serde_json::to_string(&r).unwrap_or_default());
        Ok(())
    };
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("subscriber-process: {e}");
            std::process::ExitCode::from(1)
        }
    }
}
