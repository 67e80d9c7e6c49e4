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
        single_view_inputs: Vec::new(),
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

/// The approach a test's motion event is for: whichever the session waits
/// on (see [`feed`]).
const OURS: u64 = u64::MAX;

/// Feed an input; a motion event for [`OURS`] goes to the approach the
/// session waits on.
fn feed(s: &mut Session, i: Input) -> Vec<Action> {
    let i = match i {
        Input::Motion {
            approach: OURS,
            event,
        } => Input::Motion {
            approach: s.outstanding_approach().unwrap_or(0),
            event,
        },
        i => i,
    };
    s.handle(i, NOW).expect("accepted")
}

/// The patient check of `target` passed (the patient has not moved).
fn checked(s: &mut Session, target: &str) {
    feed(
        s,
        Input::PatientChecked {
            target: target.into(),
            result: Ok(0.0),
        },
    );
}

fn motion(e: MotionEvent) -> Input {
    Input::Motion {
        approach: OURS,
        event: e,
    }
}

/// The one action is the approach to `t`.
fn is_approach(a: &[Action], t: &str) -> bool {
    matches!(a, [Action::Approach { fix: f, .. }] if *f == fix(t))
}

fn phase(p: Phase) -> Input {
    motion(MotionEvent::Phase {
        phase: p,
        at_s: 0.0,
    })
}

fn contact() -> Input {
    motion(MotionEvent::Contact {
        travel_m: 0.05,
        force_n: 15.0,
        detected_by: ContactSource::Host,
    })
}

fn finished(o: Outcome) -> Input {
    motion(MotionEvent::Finished(o))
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
        confirm_single_view: false,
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
    assert!(is_approach(&a, t), "{a:?}");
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
                confirm_single_view: false,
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
    assert!(is_approach(&a, "T1"), "{a:?}");
}

/// A move to T1 in contact, then in `then` (the hold, the retract) if given.
fn on_the_skin(then: Option<Phase>) -> Session {
    let mut s = localized();
    req(&mut s, mv("T1")).expect("move");
    checked(&mut s, "T1");
    feed(&mut s, contact());
    if let Some(p) = then {
        feed(&mut s, phase(p));
    }
    s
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
        // On the skin, where a STOP must back the probe out (or let the
        // retract go on).
        ("InContact", Box::new(|| on_the_skin(None))),
        ("Holding", Box::new(|| on_the_skin(Some(Phase::Hold)))),
        ("Retracting", Box::new(|| on_the_skin(Some(Phase::Retract)))),
        (
            "Stopped",
            Box::new(|| {
                let mut s = localized();
                req(&mut s, Request::Stop).expect("stop");
                s
            }),
        ),
    ];
    assert_eq!(reach.len(), 9, "every state but Faulted (its own test)");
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
    checked(&mut s, "T1");
    feed(&mut s, phase(Phase::Transit));
    let f = MotionFault::Overrun {
        phase: Phase::Transit,
        limit_s: 3.0,
    };
    feed(&mut s, motion(MotionEvent::Fault(f.clone())));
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
    // Only the operator clears it, once the motion thread confirms; no
    // action moves the arm by itself.
    assert!(matches!(
        req(&mut s, Request::ClearFault).expect("clear")[..],
        [Action::ClearMotionFault { .. }]
    ));
    assert_eq!(
        s.state().name(),
        "Faulted",
        "until the motion thread says so"
    );
    assert_eq!(
        req(&mut s, Request::ClearFault)
            .expect_err("under way")
            .kind,
        "busy"
    );
    assert_eq!(feed(&mut s, Input::FaultCleared(Ok(false))), []);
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
            confirm_single_view: false,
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
    checked(&mut s, "T1");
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
    checked(&mut s, "T2");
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
    checked(&mut s, "T1");
    let asked = s.outstanding_approach().expect("asked");
    let a = feed(
        &mut s,
        Input::ApproachRefused {
            approach: asked,
            kind: "envelope".into(),
            message: "outside the reach".into(),
        },
    );
    assert_eq!(s.state(), &State::Localized);
    assert!(s.scan_remaining().is_none());
    assert!(matches!(&a[0], Action::Notify(Notice::Refused { kind, .. }) if kind == "envelope"));
    // Another approach's refusal, or one after a STOP, changes nothing.
    req(&mut s, mv("T2")).expect("move");
    checked(&mut s, "T2");
    let asked = s.outstanding_approach().expect("asked");
    assert!(feed(
        &mut s,
        Input::ApproachRefused {
            approach: asked + 7,
            kind: "x".into(),
            message: "y".into()
        }
    )
    .is_empty());
    req(&mut s, Request::Stop).expect("stop");
    feed(
        &mut s,
        Input::ApproachRefused {
            approach: asked,
            kind: "stopped".into(),
            message: "y".into(),
        },
    );
    assert_eq!(s.state(), &State::Stopped);
    assert_eq!(
        s.outstanding_approach(),
        None,
        "the arm rests: nothing waits"
    );
}

/// A late `finished` of an approach a STOP ended cannot end the next one
/// (before, `stop` kept the target and the stopped approach's `finished`
/// cleared the next target's state: its `move` was never answered). And
/// the next approach waits until the stopped one has come to rest.
#[test]
fn a_late_finished_of_a_stopped_approach_changes_nothing_after_it() {
    let mut s = localized();
    req(&mut s, mv("T1")).expect("move");
    checked(&mut s, "T1");
    let first = s.outstanding_approach().expect("T1 asked");
    feed(&mut s, phase(Phase::Hold));
    req(&mut s, Request::Stop).expect("stop");
    assert_eq!(s.state(), &State::Stopped);
    // The arm still backs out: no new motion yet.
    assert_eq!(req(&mut s, mv("T2")).expect_err("busy").kind, "busy");
    // Its events after the STOP change nothing…
    feed(
        &mut s,
        Input::Motion {
            approach: first,
            event: MotionEvent::Phase {
                phase: Phase::Retract,
                at_s: 0.0,
            },
        },
    );
    assert_eq!(s.state(), &State::Stopped);
    // …its finish lets the next one begin.
    let a = feed(
        &mut s,
        Input::Motion {
            approach: first,
            event: MotionEvent::Finished(Outcome::Stopped {
                phase: Phase::Hold,
                retracted: true,
            }),
        },
    );
    assert!(
        matches!(&a[..], [Action::Notify(Notice::TargetDone { outcome, .. })] if outcome == "stopped")
    );
    req(&mut s, mv("T2")).expect("move");
    checked(&mut s, "T2");
    let second = s.outstanding_approach().expect("T2 asked");
    assert_ne!(first, second);
    feed(&mut s, phase(Phase::Transit));
    // A duplicated or late finish of the first approach: nothing.
    for _ in 0..2 {
        assert!(feed(
            &mut s,
            Input::Motion {
                approach: first,
                event: MotionEvent::Finished(completed("T1")),
            }
        )
        .is_empty());
        assert_eq!(
            s.state(),
            &State::Approaching {
                target: "T2".into()
            }
        );
    }
    approach_rest(&mut s, "T2");
}

/// Drive the approach the session waits on from transit to its end.
fn approach_rest(s: &mut Session, t: &str) {
    for i in [
        phase(Phase::ContactSearch),
        contact(),
        phase(Phase::Hold),
        phase(Phase::Retract),
    ] {
        feed(s, i);
    }
    feed(s, finished(completed(t)));
    assert_eq!(s.state(), &State::Localized);
    assert_eq!(s.outstanding_approach(), None);
}

fn single_view_record() -> LocalizationRecord {
    let mut r = record("L1");
    let mut t4 = fix("T4");
    t4.single_view_inputs = vec!["right_hip".into()];
    r.targets.insert("T4".into(), Ok(t4));
    r
}

/// A target resting on a joint placed from one view's depth moves only
/// with the operator's word (before, `move` and a `scan` with no list took
/// it like any other).
#[test]
fn single_view_targets_need_the_operators_confirmation() {
    let mut s = Session::new(SessionLimits::default());
    req(
        &mut s,
        Request::Localize {
            posture: Posture::Front,
        },
    )
    .expect("localize");
    feed(&mut s, Input::CapturedForLocalization(Ok(())));
    feed(&mut s, Input::Localized(Ok(single_view_record())));
    let e = req(&mut s, mv("T4")).expect_err("needs confirmation");
    assert_eq!(e.kind, "needs_confirmation");
    assert!(e.message.contains("T4 (on right_hip)"), "{}", e.message);
    assert_eq!(s.state(), &State::Localized);
    // A scan with no list includes T4: refused whole, naming it.
    let e = scan_of(&mut s, None).expect_err("needs confirmation");
    assert_eq!(e.kind, "needs_confirmation");
    // A scan listing only triangulated targets needs nothing.
    assert!(scan_of(&mut s, Some(vec!["T1"])).is_ok());
    req(&mut s, Request::Stop).expect("stop");
    // Confirmed: accepted.
    let a = req(
        &mut s,
        Request::Move {
            target: "T4".into(),
            localization_id: "L1".into(),
            confirm_single_view: true,
        },
    )
    .expect("confirmed");
    assert!(matches!(&a[..], [Action::CheckPatient { fix }] if fix.name == "T4"));
}

/// Halt is always accepted and latches a fault; the operator's retract
/// backs the probe out of a stopped or faulted approach and returns to
/// where it was asked; `clear_fault` waits for the motion thread's word.
#[test]
fn halt_the_operators_retract_and_a_confirmed_clear() {
    let mut s = localized();
    req(&mut s, mv("T1")).expect("move");
    checked(&mut s, "T1");
    feed(&mut s, phase(Phase::Hold));
    let a = req(&mut s, Request::Halt).expect("always accepted");
    assert_eq!(a[0], Action::Motion(OperatorInput::Halt));
    assert_eq!(s.state().name(), "Faulted");
    // Nothing to retract from while the halted approach winds down.
    assert_eq!(
        req(&mut s, Request::Retract).expect_err("busy").kind,
        "busy"
    );
    feed(
        &mut s,
        finished(Outcome::Faulted(MotionFault::OperatorHalt {
            phase: Phase::Hold,
        })),
    );
    assert_eq!(s.outstanding_approach(), None);
    // The operator backs the probe out, still faulted afterwards.
    let a = req(&mut s, Request::Retract).expect("recovery");
    let Some(Action::Recover { approach }) = a.first().cloned() else {
        panic!("{a:?}")
    };
    assert_eq!(
        s.state(),
        &State::Retracting {
            target: "T1".into()
        }
    );
    assert_eq!(req(&mut s, mv("T2")).expect_err("busy").kind, "busy");
    feed(
        &mut s,
        Input::Motion {
            approach,
            event: MotionEvent::Finished(Outcome::Retracted),
        },
    );
    assert_eq!(s.state().name(), "Faulted");
    // Nothing to do at the stand-off: the motion thread says so, the
    // state is back where it was.
    let a = req(&mut s, Request::Retract).expect("asked");
    let Some(Action::Recover { approach }) = a.first().cloned() else {
        panic!("{a:?}")
    };
    feed(
        &mut s,
        Input::ApproachRefused {
            approach,
            kind: "nothing_to_retract".into(),
            message: "at the stand-off".into(),
        },
    );
    assert_eq!(s.state().name(), "Faulted");
    // clear_fault: the motion thread refuses (still winding down), then
    // confirms.
    assert!(matches!(
        req(&mut s, Request::ClearFault).expect("asked")[..],
        [Action::ClearMotionFault { .. }]
    ));
    let e = s
        .handle(Input::FaultCleared(Err("still halting".into())), NOW)
        .expect_err("refused");
    assert_eq!(e.kind, "clear_refused");
    assert_eq!(s.state().name(), "Faulted");
    // Re-armed with the probe low: it backs out first, then rests.
    let a = req(&mut s, Request::ClearFault).expect("again");
    let Some(Action::ClearMotionFault { approach }) = a.first().cloned() else {
        panic!("{a:?}")
    };
    feed(&mut s, Input::FaultCleared(Ok(true)));
    assert_eq!(
        s.state(),
        &State::Retracting {
            target: "T1".into()
        }
    );
    feed(
        &mut s,
        Input::Motion {
            approach,
            event: MotionEvent::Finished(Outcome::Retracted),
        },
    );
    assert_eq!(s.state(), &State::Localized);
    // Retract with nothing to back out of is refused by kind.
    let mut fresh = Session::new(SessionLimits::default());
    assert_eq!(
        req(&mut fresh, Request::Stop)
            .map(|_| ())
            .and_then(|()| req(&mut fresh, Request::Retract).map(|_| ()))
            .expect_err("none")
            .kind,
        "nothing_to_retract"
    );
}

/// Pause, skip or retract while the patient check still runs call the
/// approach off before anything moves (before, the abort went to a motion
/// thread with nothing running and was lost: the check came back, the
/// approach ran to its end, the scan went on).
#[test]
fn pause_skip_and_retract_during_the_patient_check_call_the_approach_off() {
    let check = |s: &mut Session, t: &str| {
        feed(
            s,
            Input::PatientChecked {
                target: t.into(),
                result: Ok(0.0),
            },
        )
    };
    // Pause: the target waits for the resume; the check's result is moot.
    let mut s = localized();
    scan_of(&mut s, Some(vec!["T1", "T2"])).expect("scan");
    let a = req(&mut s, Request::Pause).expect("pause");
    assert!(
        matches!(&a[..], [Action::Notify(Notice::ScanPaused { remaining })] if remaining == &["T1", "T2"]),
        "{a:?}"
    );
    assert_eq!(s.state(), &State::Localized);
    assert!(check(&mut s, "T1").is_empty(), "nothing moves");
    let a = req(&mut s, Request::Resume).expect("resume");
    assert!(
        matches!(&a[..], [Action::CheckPatient { fix }] if fix.name == "T1"),
        "{a:?}"
    );
    // Skip: the next target's check begins.
    let a = req(&mut s, Request::Skip).expect("skip");
    assert!(
        matches!(&a[1..], [Action::CheckPatient { fix }] if fix.name == "T2"),
        "{a:?}"
    );
    assert!(check(&mut s, "T1").is_empty());
    assert!(is_approach(&check(&mut s, "T2"), "T2"));
    // Retract of a single move: called off.
    let mut s = localized();
    req(&mut s, mv("T1")).expect("move");
    assert!(req(&mut s, Request::Retract).expect("retract").is_empty());
    assert_eq!(s.state(), &State::Localized);
    assert!(check(&mut s, "T1").is_empty());
}
