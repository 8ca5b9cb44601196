//! The PostgreSQL store on a throwaway server (`common::pg`), two replicas' stores on one
//! database: claims never hand one job to two replicas, a worker's writes are fenced by its
//! lease, an expired lease is taken over, a cancel from any replica reaches the job, and
//! events appended by one replica wake another's subscribers.

use crate::common;

use std::sync::Arc;
use std::time::Duration;

use material_transfer::job::{Phase, Progress, ResolvedSpec};
use material_transfer::service::bridge::Bridge;
use material_transfer::service::store::pg::MAX_TAKEOVERS;
use material_transfer::service::store::PgStore;
use material_transfer::service::store::{Inserted, StoreError, TransitionUpdate};
use material_transfer::service::{EventKind, Idempotency};
use material_transfer::service::{JobState, JobStore};

fn spec() -> ResolvedSpec {
    let defaults =
        material_transfer::job::Defaults::from_manifest(&common::inproc::manifest()).unwrap();
    material_transfer::job::spec::resolve(
        &Default::default(),
        &defaults,
        &material_transfer::job::spec::InputSummary {
            num_targets: 1,
            ..Default::default()
        },
        || 1,
    )
    .unwrap()
}

fn replica(url: &str, name: &str, lease: Duration) -> Arc<PgStore> {
    let bridge = Arc::new(Bridge::new(name).unwrap());
    PgStore::open(url, name, lease, bridge).unwrap()
}

fn progress(iteration: u32) -> Progress {
    Progress {
        phase: Phase::Transfer,
        iteration,
        total: 10,
        losses: Default::default(),
    }
}

#[test]
fn claims_leases_fencing_takeover_and_notifications() {
    let Some(db) = common::pg::postgres() else {
        return;
    };
    // A long lease for `a` (it must not expire by accident), a short one for `b`.
    let a = replica(&db.url, "a", Duration::from_secs(600));
    let b = replica(&db.url, "b", Duration::from_millis(300));
    let spec = spec();
    a.insert("j1", &spec, None).unwrap();
    b.insert("j2", &spec, Some("key")).unwrap();
    assert_eq!(a.queued().unwrap(), 2);
    assert_eq!(b.position("j2").unwrap(), Some(1));

    // Oldest first, each job to one replica only.
    let c1 = a.claim().unwrap().expect("a claims j1");
    assert_eq!(
        (c1.job.id.as_str(), c1.job.state),
        ("j1", JobState::Running)
    );
    assert_eq!(c1.job.replica.as_deref(), Some("a"));
    assert_eq!(c1.taken_from, None);
    let c2 = b.claim().unwrap().expect("b claims j2");
    assert_eq!(c2.job.id, "j2");
    assert!(a.claim().unwrap().is_none(), "nothing left to claim");

    // A replica writes only to the jobs it holds.
    assert!(a.progress("j1", &progress(3), None, true).unwrap());
    assert!(!b.progress("j1", &progress(4), None, true).unwrap());
    assert!(matches!(
        b.transition("j1", JobState::Succeeded, TransitionUpdate::default()),
        Err(StoreError::LeaseLost(_))
    ));
    assert_eq!(a.get("j1").unwrap().unwrap().iteration, 3);

    // `b` stops renewing j2: once its lease ran out, `a` takes it over.
    std::thread::sleep(Duration::from_millis(600));
    let c3 = a.claim().unwrap().expect("a takes j2 over");
    assert_eq!(c3.job.id, "j2");
    assert_eq!(c3.taken_from.as_deref(), Some("b"));
    assert_eq!(c3.job.attempts, 2);
    assert_eq!(c3.job.replica.as_deref(), Some("a"));
    assert_eq!(b.renew(vec!["j2".into()]).unwrap(), vec!["j2".to_string()]);
    assert!(!b.progress("j2", &progress(5), None, true).unwrap());
    assert!(a.renew(vec!["j1".into(), "j2".into()]).unwrap().is_empty());

    // A cancel from `b` ends a job `a` runs; `a` learns it from its next renewal.
    let mut rx = a.subscribe();
    rx.borrow_and_update();
    b.transition(
        "j1",
        JobState::Canceled,
        TransitionUpdate {
            reason: Some("canceled by request".into()),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(a.renew(vec!["j1".into()]).unwrap(), vec!["j1".to_string()]);
    // ... and `a`'s subscribers were woken by `b`'s events (LISTEN/NOTIFY or the poll).
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .unwrap();
    // The timeout only keeps a broken build from hanging the suite.
    let woke =
        rt.block_on(async { tokio::time::timeout(Duration::from_secs(60), rx.changed()).await });
    assert!(
        matches!(woke, Ok(Ok(()))),
        "no wake-up for the other replica's events"
    );
    let kinds: Vec<String> = a
        .events_after("j1", 0, 100)
        .unwrap()
        .iter()
        .map(|e| e.kind.as_str().to_string())
        .collect();
    assert_eq!(kinds, ["state", "state", "progress", "state", "end"]);

    // The outcome of the job `a` took over, then retention.
    a.transition("j2", JobState::Succeeded, TransitionUpdate::default())
        .unwrap();
    let done = b.get("j2").unwrap().unwrap();
    assert_eq!(done.state, JobState::Succeeded);
    let listed = b.list(None, Some("key"), None, 10).unwrap();
    assert_eq!(listed.len(), 1);
    let old = b.expired(i64::MAX).unwrap();
    assert_eq!(old, ["j1", "j2"]);
    assert!(b.delete("j1").unwrap());
    assert!(a.get("j1").unwrap().is_none());
    assert!(a.events_after("j1", 0, 10).unwrap().is_empty());

    // A job whose replica keeps dying is failed after MAX_TAKEOVERS takeovers, not retried
    // forever.
    b.insert("j3", &spec, None).unwrap();
    let first = b.claim().unwrap().expect("b claims j3");
    assert_eq!(first.job.id, "j3");
    for n in 1..=MAX_TAKEOVERS {
        std::thread::sleep(Duration::from_millis(400));
        let again = b.claim().unwrap().expect("taken over again");
        assert_eq!(
            (again.job.id.as_str(), again.job.attempts),
            ("j3", n as u32 + 1)
        );
    }
    std::thread::sleep(Duration::from_millis(400));
    assert!(
        b.claim().unwrap().is_none(),
        "a job past its takeovers is not claimed"
    );
    let failed = a.get("j3").unwrap().unwrap();
    assert_eq!(failed.state, JobState::Failed);
    assert_eq!(failed.error.unwrap().code, "internal_error");
    let last = a.events_after("j3", 0, 100).unwrap();
    assert_eq!(last.last().unwrap().kind.as_str(), "end");

    // An idempotency key gives one job per owner, whichever replica sees the retry; records
    // about a finished job (webhook attempts) still append.
    let idem = Idempotency {
        key: "k1".into(),
        request_sha256: "abc".into(),
    };
    assert!(matches!(
        a.insert_idempotent("j4", &spec, Some("key"), &idem)
            .unwrap(),
        Inserted::New(_)
    ));
    match b
        .insert_idempotent("j5", &spec, Some("key"), &idem)
        .unwrap()
    {
        Inserted::Existing {
            job,
            request_sha256,
        } => assert_eq!((job.id.as_str(), request_sha256.as_str()), ("j4", "abc")),
        Inserted::New(job) => panic!("a second job {} for one key", job.id),
    }
    assert!(b.get("j5").unwrap().is_none());
    assert!(matches!(
        b.insert_idempotent("j6", &spec, None, &idem).unwrap(),
        Inserted::New(_)
    ));
    let (found, digest) = b.find_idempotent(Some("key"), "k1").unwrap().unwrap();
    assert_eq!((found.id.as_str(), digest.as_str()), ("j4", "abc"));
    assert!(a
        .event("j3", EventKind::Webhook, serde_json::json!({"attempt": 1}))
        .unwrap());
    assert!(!a
        .event("nope", EventKind::Webhook, serde_json::json!({}))
        .unwrap());
}
