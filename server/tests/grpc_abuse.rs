//! The gRPC listener under clients that connect and say nothing: each is
//! cut off once `limits.grpc_first_byte_timeout_s` has passed, connections
//! beyond `limits.grpc_max_connections` are closed on arrival and counted,
//! and once the silent ones are gone a scanner connects and is served.

mod support;

use std::time::{Duration, Instant};

use e3pose_proto::convert::navigator_from_volume;
use support::{client_with_session, closed_within, oracle_server, plain_navigator};
use tokio::net::TcpStream;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_grpc_connections_are_cut_off_and_the_cap_holds() {
    const CAP: usize = 8;
    let dir = tempfile::tempdir().expect("tmp");
    let s = oracle_server(dir.path(), |cfg| {
        cfg.limits.grpc_first_byte_timeout_s = 1.0;
        cfg.limits.grpc_max_connections = CAP;
    })
    .await;
    let refused = || s.state.observers.metrics.grpc_refused.get();

    let t0 = Instant::now();
    let mut silent = Vec::new();
    for _ in 0..CAP {
        silent.push(TcpStream::connect(s.grpc_addr).await.expect("connect"));
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(refused(), 0, "the cap was not reached yet");
    // Beyond the cap: closed, with nothing served (not even the server's
    // HTTP/2 settings), and counted.
    let mut extra = TcpStream::connect(s.grpc_addr).await.expect("connect");
    let sent = closed_within(&mut extra, Duration::from_secs(5))
        .await
        .expect("a connection beyond the cap is closed");
    assert!(
        sent.is_empty(),
        "{} bytes served beyond the cap",
        sent.len()
    );
    assert_eq!(refused(), 1);

    // Each silent client is cut off after the limit, not before.
    for (i, c) in silent.iter_mut().enumerate() {
        closed_within(c, Duration::from_secs(10))
            .await
            .unwrap_or_else(|e| panic!("silent client {i}: {e}"));
    }
    assert!(
        t0.elapsed() >= Duration::from_millis(900),
        "cut off after {:?}, before the limit",
        t0.elapsed()
    );

    // Room again: a scanner connects and is served, and its connection,
    // which spoke at once, outlives the limit.
    let (mut c, id) = client_with_session(&s, 2).await;
    let volume = plain_navigator();
    for k in 0..2 {
        if k == 1 {
            tokio::time::sleep(Duration::from_millis(1500)).await;
        }
        let p = c
            .estimate(navigator_from_volume(&id, k, 3.0 * f64::from(k), &volume))
            .await
            .unwrap_or_else(|e| panic!("navigator {k}: {e}"))
            .into_inner();
        support::assert_served(&p, k);
    }
    assert_eq!(refused(), 1);
    tokio::time::timeout(Duration::from_secs(60), s.shutdown())
        .await
        .expect("shutdown")
        .expect("clean shutdown");
}
