//! The typed session client (`sqdm_learner_client`) against a learner in this
//! process on loopback: the sequence the simulation and the load test use, resuming a stream,
//! a rejected line, API keys and the affinity key.

use std::time::{Duration, Instant};

use sqdm_client::step::{answers, line_with_deadline};
use sqdm_learner::auth::{Secret, SecurityConfig};
use sqdm_learner::server::{RunningServer, ServeConfig};
use sqdm_learner_client::proto::{self, GridGeometry, SessionConfig};
use sqdm_learner_client::{
    ClientError, CreateOptions, LearnerSession, SessionHandle, affinity_key, connect, scan_line,
};

const PPL: usize = 8;

fn config() -> SessionConfig {
    SessionConfig {
        grid: Some(GridGeometry {
            pixels_per_line: PPL as u32,
            lines: 6,
            pitch_x: 1.0,
            pitch_y: 1.0,
            origin_x: 0.0,
            origin_y: 0.0,
        }),
        method: proto::Method::Fitc as i32,
        dip: proto::Dip::VPlus as i32,
        ..Default::default()
    }
}

fn line(y: usize) -> Vec<f64> {
    (0..PPL).map(|x| 0.5 + 0.01 * (x + y) as f64).collect()
}

async fn server(api_keys: Vec<Secret>) -> RunningServer {
    let cfg = ServeConfig {
        grpc_addr: ([127, 0, 0, 1], 0).into(),
        http_addr: ([127, 0, 0, 1], 0).into(),
        security: SecurityConfig {
            api_keys,
            ..Default::default()
        },
        ..Default::default()
    };
    sqdm_learner::server::start(cfg).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lines_get_predictions_in_time_and_a_reopened_stream_says_where_to_resume() {
    let srv = server(vec![]).await;
    let client = connect(&format!("http://{}", srv.grpc_addr)).await.unwrap();
    let session = LearnerSession::create(client.clone(), config())
        .await
        .unwrap();
    let mut s = session.open().await.unwrap();
    let opened = s.opened().clone();
    assert_eq!((opened.lines_received, opened.last_line_index), (0, -1));
    for y in 0..3 {
        // A generous budget: the refined prediction of a 8-pixel grid comes long before it.
        let a = line_with_deadline(&mut s, scan_line(y as u32, line(y), 5.0))
            .await
            .unwrap();
        let best = a.best().expect("a prediction within 5 s");
        assert_eq!(best.prediction.target_line, y as u32 + 1);
        assert_eq!(best.prediction.mean.len(), PPL);
        assert!(a.rejected.is_none());
        if let (Some(p), Some(r)) = (&a.provisional, &a.refined) {
            assert!(p.after <= r.after);
            assert!(r.prediction.model_version > p.prediction.model_version);
        }
    }
    // A new stream on the same session: the server holds three lines.
    let mut s = session.open().await.unwrap();
    let again = s.opened();
    assert_eq!((again.lines_received, again.last_line_index), (3, 2));
    // The same session from its handle alone, as another process would read it.
    let saved = serde_json::to_string(session.handle()).unwrap();
    let handle: SessionHandle = serde_json::from_str(&saved).unwrap();
    let mut other = LearnerSession::attach(client, handle);
    assert_eq!(other.info().await.unwrap().lines_received, 3);
    // A line of the wrong length is rejected; the stream stays open for the next line.
    let a = line_with_deadline(&mut s, scan_line(3, vec![0.5; PPL - 1], 5.0))
        .await
        .unwrap();
    let e = a.rejected.clone().expect("the short line is rejected");
    assert_eq!(e.line_index, 3);
    assert_eq!(e.code, tonic::Code::InvalidArgument as u32);
    assert!(e.message.contains("values"), "{}", e.message);
    assert!(a.best().is_none());
    let a = line_with_deadline(&mut s, scan_line(3, line(3), 5.0))
        .await
        .unwrap();
    assert!(a.best().is_some());
    drop(s);
    session.close().await.unwrap();
    assert!(matches!(
        other.info().await,
        Err(ClientError::Status {
            call: "GetSession",
            ..
        })
    ));
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn answers_missed_by_a_deadline_are_not_lost_to_the_next_wait() {
    let srv = server(vec![]).await;
    let client = connect(&format!("http://{}", srv.grpc_addr)).await.unwrap();
    let session = LearnerSession::create(client, config()).await.unwrap();
    let mut s = session.open().await.unwrap();
    let sent = Instant::now();
    s.send_line(scan_line(0, line(0), 5.0)).await.unwrap();
    // A deadline already past: only what is there already, and no error.
    let first = answers(&mut s, 1, sent, Instant::now() - Duration::from_millis(1))
        .await
        .unwrap();
    let rest = answers(&mut s, 1, sent, Instant::now() + Duration::from_secs(5))
        .await
        .unwrap();
    // Between the two waits each prediction of line 1 arrives exactly once.
    let provisional = [&first, &rest]
        .iter()
        .filter(|a| a.provisional.is_some())
        .count();
    assert_eq!(provisional, 1, "{first:?} {rest:?}");
    assert!(
        first.refined.is_some() != rest.refined.is_some(),
        "{first:?} {rest:?}"
    );
    drop(s);
    session.close().await.unwrap();
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn create_carries_the_api_key_and_the_affinity_key_becomes_the_session_id() {
    let srv = server(vec![Secret::new("test-key-0123")]).await;
    let client = connect(&format!("http://{}", srv.grpc_addr)).await.unwrap();
    let e = LearnerSession::create(client.clone(), config())
        .await
        .unwrap_err();
    match e {
        ClientError::Status { call, status } => {
            assert_eq!(call, "CreateSession");
            assert_eq!(status.code(), tonic::Code::Unauthenticated);
        }
        other => panic!("{other:?}"),
    }
    let key = affinity_key();
    let opts = CreateOptions {
        api_key: Some("test-key-0123".into()),
        affinity_key: Some(key.clone()),
        ..Default::default()
    };
    let s = LearnerSession::create_with(client, config(), &opts)
        .await
        .unwrap();
    assert_eq!(s.id(), key);
    assert_eq!(s.open().await.unwrap().opened().lines_received, 0);
    s.close().await.unwrap();
    srv.shutdown().await;
}

#[tokio::test]
async fn a_url_that_is_not_an_endpoint_is_an_error_naming_it() {
    let e = connect("not a url").await.unwrap_err();
    assert!(matches!(e, ClientError::NoScheme { .. }), "{e:?}");
    assert!(e.to_string().contains("not a url"), "{e}");
    let e = connect("http://not a url").await.unwrap_err();
    assert!(matches!(e, ClientError::Url { .. }), "{e:?}");
    assert!(e.to_string().contains("http://not a url"), "{e}");
}
