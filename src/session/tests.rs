use std::collections::BTreeMap;

use nalgebra::{Matrix3, Point3, Vector3};
use pleura_robot::ContactSource;

use super::*;
use crate::motion::events::{ApproachReport, MotionFault};

const NOW: f64 = 1.8e9;

fn fix(name: &str) -> TargetFix {
    TargetFix {
        name: name.into(),
        position_in_base: Point3::new(0.3, 0.1, 0.05),
        normal_in_base: Vector3::z(),
        base_from_tool: Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)),
        captured_at_s: NOW - 1.0,
    }
}

fn record(id: &str) -> LocalizationRecord {
    let mut targets = BTreeMap::new();
    for n in ["T1", "T2", "T1L", "T2L"] {
        targets.insert(n.to_owned(), Ok(fix(n)));
    }
    targets.insert(
        "T4".to_owned(),
        Err(FixRefusal::PaperMode {
            target: "T4".into(),
        }),
    );
    LocalizationRecord {
        id: id.into(),
        posture: Posture::Front,
        captured_at_s: NOW - 1.0,
        targets,
    }
}

fn req(s: &mut Session, r: Request) -> Result<Vec<Action>, Refusal> {
    s.handle(Input::Request(r), NOW)
}

fn feed(s: &mut Session, i: Input) -> Vec<Action> {
    s.handle(i, NOW).expect("accepted")
}

fn phase(p: Phase) -> Input {
    Input::Motion(MotionEvent::Phase {
        phase: p,
        at_s: 0.0,
    })
}

fn contact() -> Input {
    Input::Motion(MotionEvent::Contact {
        travel_m: 0.05,
        force_n: 15.0,
        detected_by: ContactSource::Host,
    })
}

fn finished(o: Outcome) -> Input {
    Input::Motion(MotionEvent::Finished(o))
}

fn completed(target: &str) -> Outcome {
    Outcome::Completed(ApproachReport {
        target: target.into(),
        contact_travel_m: 0.05,
        contact_force_n: 15.0,
        detected_by: ContactSource::Host,
        phases: Vec::new(),
    })
}

fn localized() -> Session {
    let mut s = Session::new(SessionLimits::default());
    assert_eq!(
        req(
            &mut s,
            Request::Localize {
                posture: Posture::Front
            }
        )
        .expect("localize"),
        [Action::Localize {
            posture: Posture::Front
        }]
    );
    assert_eq!(s.state(), &State::Capturing);
    feed(&mut s, Input::CapturedForLocalization(Ok(())));
    assert_eq!(s.state(), &State::Estimating);
    feed(&mut s, Input::Localized(Ok(record("L1"))));
    assert_eq!(s.state(), &State::Localized);
    s
}

fn mv(target: &str) -> Request {
    Request::Move {
        target: target.into(),
        localization_id: "L1".into(),
    }
}

/// Drive an accepted approach of `t` to its end with `outcome`.
fn approach(s: &mut Session, t: &str, outcome: Outcome) -> Vec<Action> {
    let a = feed(
        s,
        Input::PatientChecked {
            target: t.into(),
            result: Ok(0.002),
        },
    );
    assert_eq!(a, [Action::Approach { fix: fix(t) }]);
    for (i, want) in [
        (
            phase(Phase::Transit),
            State::Approaching { target: t.into() },
        ),
        (
            phase(Phase::ContactSearch),
            State::Approaching { target: t.into() },
        ),
        (contact(), State::InContact { target: t.into() }),
        (phase(Phase::Hold), State::Holding { target: t.into() }),
        (
            phase(Phase::Retract),
            State::Retracting { target: t.into() },
        ),
    ] {
        feed(s, i);
        assert_eq!(s.state(), &want);
    }
    feed(s, finished(outcome))
}

#[test]
fn one_move_goes_through_every_state_in_order_and_back_to_localized() {
    let mut s = localized();
    let a = req(&mut s, mv("T1")).expect("move");
    assert_eq!(a, [Action::CheckPatient { fix: fix("T1") }]);
    assert_eq!(
        s.state(),
        &State::Approaching {
            target: "T1".into()
        }
    );
    let a = approach(&mut s, "T1", completed("T1"));
    assert_eq!(s.state(), &State::Localized);
    assert_eq!(
        a,
        [Action::Notify(Notice::TargetDone {
            target: "T1".into(),
            outcome: "completed".into()
        })]
    );
    // The localization stays for the next move.
    assert!(req(&mut s, mv("T2")).is_ok());
}

#[test]
fn a_move_is_refused_by_kind_and_changes_nothing() {
    let mut fresh = Session::new(SessionLimits::default());
    assert_eq!(
        req(&mut fresh, mv("T1")).expect_err("none").kind,
        "unknown_localization"
    );
    let mut s = localized();
    let cases = [
        (
            Request::Move {
                target: "T1".into(),
                localization_id: "L0".into(),
            },
            "unknown_localization",
        ),
        (mv("T9"), "unknown_target"),
        (mv("T4"), "target_refused"),
    ];
    for (r, kind) in cases {
        let before = s.clone();
        assert_eq!(req(&mut s, r).expect_err(kind).kind, kind);
        assert_eq!(s.state(), before.state());
    }
    // Stale: older than the limit, and a clock that is NaN is never fresh.
    for now in [NOW + 30.0, f64::NAN] {
        let e = s.handle(Input::Request(mv("T1")), now).expect_err("stale");
        assert_eq!(e.kind, "stale_localization");
    }
    assert_eq!(s.state(), &State::Localized);
    // Busy while estimating.
    let mut b = Session::new(SessionLimits::default());
    req(
        &mut b,
        Request::Localize {
            posture: Posture::Front,
        },
    )
    .expect("localize");
    assert_eq!(req(&mut b, mv("T1")).expect_err("busy").kind, "busy");
    assert_eq!(
        req(
            &mut b,
            Request::Localize {
                posture: Posture::Side
            }
        )
        .expect_err("busy")
        .kind,
        "busy"
    );
}

#[test]
fn a_patient_who_moved_is_not_approached_and_the_localization_is_dropped() {
    for (result, kind) in [
        (Ok(0.0101), "patient_moved"),
        (Ok(f64::NAN), "patient_moved"),
        (
            Err("camera cam0 gave no depth".to_string()),
            "patient_unverified",
        ),
    ] {
        let mut s = localized();
        req(&mut s, mv("T1")).expect("move");
        let e = s
            .handle(
                Input::PatientChecked {
                    target: "T1".into(),
                    result,
                },
                NOW,
            )
            .expect_err(kind);
        assert_eq!(e.kind, kind);
        assert_eq!(s.state(), &State::Idle);
        assert!(s.localization().is_none());
        assert_eq!(
            req(&mut s, mv("T1")).expect_err("gone").kind,
            "unknown_localization"
        );
    }
    // Within the limit the approach begins.
    let mut s = localized();
    req(&mut s, mv("T1")).expect("move");
    let a = feed(
        &mut s,
        Input::PatientChecked {
            target: "T1".into(),
            result: Ok(0.0099),
        },
    );
    assert_eq!(a, [Action::Approach { fix: fix("T1") }]);
}

#[test]
fn stop_is_accepted_in_every_state_and_stops_the_arm() {
    // Reach each state, then STOP.
    type Make = Box<dyn Fn() -> Session>;
    let reach: Vec<(&str, Make)> = vec![
        ("Idle", Box::new(|| Session::new(SessionLimits::default()))),
        (
            "Capturing",
            Box::new(|| {
                let mut s = Session::new(SessionLimits::default());
                req(
                    &mut s,
                    Request::Capture {
                        posture: Posture::Front,
                    },
                )
                .expect("capture");
                s
            }),
        ),
        (
            "Estimating",
            Box::new(|| {
                let mut s = Session::new(SessionLimits::default());
                req(
                    &mut s,
                    Request::Localize {
                        posture: Posture::Front,
                    },
                )
                .expect("localize");
                feed(&mut s, Input::CapturedForLocalization(Ok(())));
                s
            }),
        ),
        ("Localized", Box::new(localized)),
        (
            "Approaching",
            Box::new(|| {
                let mut s = localized();
                req(&mut s, mv("T1")).expect("move");
                s
            }),
        ),
        (
            "InContact",
            Box::new(|| {
                let mut s = localized();
                req(&mut s, mv("T1")).expect("move");
                feed(
                    &mut s,
                    Input::PatientChecked {
                        target: "T1".into(),
                        result: Ok(0.0),
                    },
                );
                feed(&mut s, contact());
                s
            }),
        ),
    ];
    for (name, make) in &reach {
        let mut s = make();
        assert_eq!(s.state().name(), *name);
        let a = req(&mut s, Request::Stop).expect("STOP is always accepted");
        assert_eq!(a[0], Action::Motion(OperatorInput::Stop), "{name}");
        assert_eq!(s.state(), &State::Stopped, "{name}");
        // What was under way and answers late changes nothing.
        feed(&mut s, Input::Localized(Ok(record("L2"))));
        feed(&mut s, Input::Captured(Ok(())));
        assert!(feed(
            &mut s,
            Input::PatientChecked {
                target: "T1".into(),
                result: Ok(0.0)
            }
        )
        .is_empty());
        assert_eq!(s.state(), &State::Stopped, "{name}");
    }
    // From Stopped the operator may start again.
    let mut s = localized();
    req(&mut s, Request::Stop).expect("stop");
    assert!(req(&mut s, mv("T1")).is_ok());
}

#[test]
fn a_fault_latches_until_cleared_and_nothing_rearms_the_arm() {
    let mut s = localized();
    req(&mut s, mv("T1")).expect("move");
    feed(
        &mut s,
        Input::PatientChecked {
            target: "T1".into(),
            result: Ok(0.0),
        },
    );
    feed(&mut s, phase(Phase::Transit));
    let f = MotionFault::Overrun {
        phase: Phase::Transit,
        limit_s: 3.0,
    };
    feed(&mut s, Input::Motion(MotionEvent::Fault(f.clone())));
    assert_eq!(s.state().name(), "Faulted");
    // The approach backs out and finishes faulted: still Faulted.
    feed(&mut s, finished(Outcome::Faulted(f)));
    assert_eq!(s.state().name(), "Faulted");
    for r in [
        mv("T1"),
        Request::Localize {
            posture: Posture::Front,
        },
        Request::Capture {
            posture: Posture::Front,
        },
    ] {
        assert_eq!(req(&mut s, r).expect_err("faulted").kind, "faulted");
    }
    // STOP is accepted and keeps the fault.
    req(&mut s, Request::Stop).expect("stop");
    assert_eq!(s.state().name(), "Faulted");
    // Only the operator clears it; no action moves the arm by itself.
    assert_eq!(req(&mut s, Request::ClearFault).expect("clear"), []);
    assert_eq!(s.state(), &State::Localized);
    assert_eq!(
        req(&mut s, Request::ClearFault).expect_err("twice").kind,
        "invalid_state"
    );
    assert!(s.continue_scan(NOW).is_empty());
    // A component fault during motion stops the arm.
    let mut s = localized();
    req(&mut s, mv("T1")).expect("move");
    let a = feed(&mut s, Input::Fault("camera cam1 vanished".into()));
    assert_eq!(a, [Action::Motion(OperatorInput::Stop)]);
    assert_eq!(
        s.state(),
        &State::Faulted {
            reason: "camera cam1 vanished".into()
        }
    );
}

fn scan_of(s: &mut Session, targets: Option<Vec<&str>>) -> Result<Vec<Action>, Refusal> {
    req(
        s,
        Request::Scan {
            localization_id: "L1".into(),
            targets: targets.map(|t| t.into_iter().map(str::to_owned).collect()),
        },
    )
}

#[test]
fn a_scan_visits_its_targets_in_protocol_order() {
    let mut s = localized();
    let a = scan_of(&mut s, Some(vec!["T2L", "T1", "T2"])).expect("scan");
    assert_eq!(a, [Action::CheckPatient { fix: fix("T1") }]);
    let mut visited = Vec::new();
    for t in ["T1", "T2", "T2L"] {
        approach(&mut s, t, completed(t));
        visited.push(t.to_owned());
        let next = s.continue_scan(NOW);
        match next.first() {
            Some(Action::CheckPatient { fix }) => assert_ne!(fix.name, t),
            Some(Action::Notify(Notice::ScanDone {
                visited: v,
                skipped,
            })) => {
                assert_eq!(v, &visited);
                assert!(skipped.is_empty());
            }
            other => panic!("after {t}: {other:?}"),
        }
    }
    assert_eq!(s.state(), &State::Localized);
    assert!(s.scan_remaining().is_none());
    // Without a list: every placed target, protocol order (T4 was refused).
    let mut s = localized();
    scan_of(&mut s, None).expect("scan");
    assert_eq!(
        s.scan_remaining().expect("scan"),
        ["T2".to_owned(), "T1L".to_owned(), "T2L".to_owned()]
    );
}

#[test]
fn a_scan_with_a_target_it_cannot_visit_is_refused_whole() {
    let mut s = localized();
    for (t, kind) in [
        (vec!["T1", "T4"], "target_refused"),
        (vec!["T1", "T7"], "unknown_target"),
        (vec!["T1", "T1"], "bad_request"),
        (vec![], "bad_request"),
    ] {
        assert_eq!(scan_of(&mut s, Some(t)).expect_err(kind).kind, kind);
        assert_eq!(s.state(), &State::Localized);
        assert!(s.scan_remaining().is_none());
    }
}

#[test]
fn pause_resume_and_skip_control_a_scan() {
    let mut s = localized();
    scan_of(&mut s, Some(vec!["T1", "T2", "T1L"])).expect("scan");
    feed(
        &mut s,
        Input::PatientChecked {
            target: "T1".into(),
            result: Ok(0.0),
        },
    );
    feed(&mut s, contact());
    // Pause on the skin: a controlled retract, then paused with T1 first.
    assert_eq!(
        req(&mut s, Request::Pause).expect("pause"),
        [Action::Motion(OperatorInput::Abort)]
    );
    let a = feed(
        &mut s,
        finished(Outcome::Aborted {
            phase: Phase::Hold,
            retracted: true,
        }),
    );
    assert!(a.contains(&Action::Notify(Notice::ScanPaused {
        remaining: vec!["T1".into(), "T2".into(), "T1L".into()]
    })));
    assert!(s.continue_scan(NOW).is_empty(), "paused: nothing moves");
    assert_eq!(
        req(&mut s, Request::Pause).expect_err("paused").kind,
        "invalid_state"
    );
    // Skip while paused drops T1; resume goes to T2.
    req(&mut s, Request::Skip).expect("skip");
    let a = req(&mut s, Request::Resume).expect("resume");
    assert_eq!(a, [Action::CheckPatient { fix: fix("T2") }]);
    // Skip during motion: aborted, then the next target.
    feed(
        &mut s,
        Input::PatientChecked {
            target: "T2".into(),
            result: Ok(0.0),
        },
    );
    assert_eq!(
        req(&mut s, Request::Skip).expect("skip"),
        [Action::Motion(OperatorInput::Abort)]
    );
    feed(
        &mut s,
        finished(Outcome::Aborted {
            phase: Phase::Transit,
            retracted: false,
        }),
    );
    assert_eq!(
        s.continue_scan(NOW),
        [Action::CheckPatient { fix: fix("T1L") }]
    );
    approach(&mut s, "T1L", completed("T1L"));
    assert_eq!(
        s.continue_scan(NOW),
        [Action::Notify(Notice::ScanDone {
            visited: vec!["T1L".into()],
            skipped: vec!["T1".into(), "T2".into()]
        })]
    );
    // Resume with nothing paused is refused.
    assert_eq!(
        req(&mut s, Request::Resume).expect_err("none").kind,
        "invalid_state"
    );
}

#[test]
fn a_scan_that_outlives_its_localization_ends_instead_of_moving() {
    let mut s = localized();
    scan_of(&mut s, Some(vec!["T1", "T2"])).expect("scan");
    approach(&mut s, "T1", completed("T1"));
    let a = s.continue_scan(NOW + 60.0);
    assert!(
        matches!(&a[0], Action::Notify(Notice::Refused { kind, .. }) if kind == "stale_localization"),
        "{a:?}"
    );
    assert!(!a
        .iter()
        .any(|x| matches!(x, Action::CheckPatient { .. } | Action::Approach { .. })));
    assert!(s.scan_remaining().is_none());
}

#[test]
fn shutdown_stops_motion_and_then_only_stop_is_accepted() {
    let mut s = localized();
    req(&mut s, mv("T1")).expect("move");
    let a = req(&mut s, Request::Shutdown).expect("shutdown");
    assert_eq!(a, [Action::Motion(OperatorInput::Stop), Action::Exit]);
    assert!(s.shutting_down());
    assert_eq!(
        req(&mut s, mv("T1")).expect_err("closing").kind,
        "shutting_down"
    );
    assert!(req(&mut s, Request::Stop).is_ok());
}

#[test]
fn a_failed_capture_or_localization_leaves_the_session_at_rest_and_says_why() {
    let mut s = Session::new(SessionLimits::default());
    req(
        &mut s,
        Request::Localize {
            posture: Posture::Side,
        },
    )
    .expect("localize");
    let a = feed(
        &mut s,
        Input::CapturedForLocalization(Err("cam1: no frame in 2 s".into())),
    );
    assert_eq!(s.state(), &State::Idle);
    assert!(
        matches!(&a[0], Action::Notify(Notice::Refused { kind, .. }) if kind == "capture_failed")
    );
    let mut s = localized();
    req(
        &mut s,
        Request::Localize {
            posture: Posture::Front,
        },
    )
    .expect("again");
    assert!(
        s.localization().is_none(),
        "a new localization replaces the old at once"
    );
    feed(&mut s, Input::CapturedForLocalization(Ok(())));
    let a = feed(&mut s, Input::Localized(Err("no keypoints".into())));
    assert_eq!(s.state(), &State::Idle);
    assert!(
        matches!(&a[0], Action::Notify(Notice::Refused { kind, .. }) if kind == "localization_failed")
    );
}

#[test]
fn state_names_are_the_protocols() {
    let v = serde_json::to_value(State::InContact {
        target: "T1".into(),
    })
    .expect("json");
    assert_eq!(v, serde_json::json!({"state": "InContact", "target": "T1"}));
    assert_eq!(
        serde_json::to_value(State::Idle).expect("json"),
        serde_json::json!({"state": "Idle"})
    );
    for s in [
        State::Idle,
        State::Capturing,
        State::Estimating,
        State::Localized,
        State::Approaching { target: "T".into() },
        State::InContact { target: "T".into() },
        State::Holding { target: "T".into() },
        State::Retracting { target: "T".into() },
        State::Faulted { reason: "r".into() },
        State::Stopped,
    ] {
        assert_eq!(serde_json::to_value(&s).expect("json")["state"], s.name());
    }
}

#[test]
fn an_approach_the_executor_refuses_returns_to_localized_and_ends_the_scan() {
    let mut s = localized();
    scan_of(&mut s, Some(vec!["T1", "T2"])).expect("scan");
    feed(
        &mut s,
        Input::PatientChecked {
            target: "T1".into(),
            result: Ok(0.0),
        },
    );
    let a = feed(
        &mut s,
        Input::ApproachRefused {
            target: "T1".into(),
            kind: "envelope".into(),
            message: "outside the reach".into(),
        },
    );
    assert_eq!(s.state(), &State::Localized);
    assert!(s.scan_remaining().is_none());
    assert!(matches!(&a[0], Action::Notify(Notice::Refused { kind, .. }) if kind == "envelope"));
    // Another target's refusal, or one after a STOP, changes nothing.
    req(&mut s, mv("T2")).expect("move");
    req(&mut s, Request::Stop).expect("stop");
    assert!(feed(
        &mut s,
        Input::ApproachRefused {
            target: "T2".into(),
            kind: "x".into(),
            message: "y".into()
        }
    )
    .is_empty());
    assert_eq!(s.state(), &State::Stopped);
}
