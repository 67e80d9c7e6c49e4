//! Pairing the cameras' views by their frame counters under hardware sync
//! (`inter_cam_sync_mode` 1 on one camera, 2 on the others): the master's
//! pulse triggers every exposure, so the views of one instant carry frame
//! counters a fixed offset apart, and host arrival (USB, scheduling) says
//! nothing reliable about which exposure a frame is. The offsets are
//! learned once per stream start of every camera, from a set whose
//! arrivals are well within one frame period, and from then on a set is
//! one instant only if every counter keeps its offset; one that does not
//! (a camera that delivered the next trigger's frame) is taken again.
//! Pure: the caller hands the counters, arrivals and stream epochs.

/// One camera's side of a candidate set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// The stream's start count (bumped on every (re)start: a restarted
    /// camera's counter begins again).
    pub epoch: u64,
    /// The depth frame's counter (librealsense `frame_number`).
    pub counter: u64,
    /// When the host received it (s).
    pub host_s: f64,
}

/// Why a set is not one instant.
#[derive(Debug, Clone, PartialEq)]
pub enum Unpaired {
    /// Offsets not learned yet and the arrivals too far apart to learn
    /// them from (ms, and the bound).
    Spread { spread_ms: f64, bound_ms: f64 },
    /// Camera `index`'s counter is not the first camera's plus its offset.
    Counter {
        index: usize,
        counter: u64,
        expected: i128,
    },
}

impl std::fmt::Display for Unpaired {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Spread {
                spread_ms,
                bound_ms,
            } => write!(
                f,
                "views {spread_ms:.1} ms apart, more than the {bound_ms:.1} ms (half a frame period) the counters' offsets are learned within"
            ),
            Self::Counter {
                index,
                counter,
                expected,
            } => write!(
                f,
                "camera {index}'s frame {counter} is not the first camera's exposure (frame {expected} expected under hardware sync)"
            ),
        }
    }
}

/// The learned offsets of every camera's counter from the first's.
#[derive(Debug, Clone, PartialEq)]
pub struct CounterPairing {
    frame_period_ms: f64,
    learned: Option<Learned>,
}

#[derive(Debug, Clone, PartialEq)]
struct Learned {
    epochs: Vec<u64>,
    offsets: Vec<i128>,
}

impl CounterPairing {
    /// For cameras at `fps` frames per second.
    #[must_use]
    pub fn new(fps: f64) -> Self {
        Self {
            frame_period_ms: 1e3 / fps.max(1e-3),
            learned: None,
        }
    }

    /// Whether the offsets are known for these epochs.
    #[must_use]
    pub fn learned_for(&self, set: &[Candidate]) -> bool {
        self.learned
            .as_ref()
            .is_some_and(|l| l.epochs.iter().copied().eq(set.iter().map(|c| c.epoch)))
    }

    /// Judge one set (one candidate per camera, the first the reference):
    /// `Ok` when it is one exposure instant (learning the offsets if this
    /// is the first set since a camera's stream started).
    pub fn judge(&mut self, set: &[Candidate]) -> Result<(), Unpaired> {
        let Some(first) = set.first() else {
            return Ok(());
        };
        if !self.learned_for(set) {
            let lo = set.iter().map(|c| c.host_s).fold(f64::INFINITY, f64::min);
            let hi = set
                .iter()
                .map(|c| c.host_s)
                .fold(f64::NEG_INFINITY, f64::max);
            // f64::min and max skip a NaN: an arrival that is not a time
            // makes the spread unknown, never zero.
            let spread_ms = if set.iter().all(|c| c.host_s.is_finite()) {
                (hi - lo) * 1e3
            } else {
                f64::NAN
            };
            let bound_ms = self.frame_period_ms / 2.0;
            if spread_ms.is_nan() || spread_ms >= bound_ms {
                self.learned = None;
                return Err(Unpaired::Spread {
                    spread_ms,
                    bound_ms,
                });
            }
            self.learned = Some(Learned {
                epochs: set.iter().map(|c| c.epoch).collect(),
                offsets: set
                    .iter()
                    .map(|c| i128::from(c.counter) - i128::from(first.counter))
                    .collect(),
            });
            return Ok(());
        }
        let Some(l) = &self.learned else {
            return Ok(());
        };
        for (index, (c, off)) in set.iter().zip(&l.offsets).enumerate() {
            let expected = i128::from(first.counter) + off;
            if i128::from(c.counter) != expected {
                return Err(Unpaired::Counter {
                    index,
                    counter: c.counter,
                    expected,
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(epoch: u64, counter: u64, host_s: f64) -> Candidate {
        Candidate {
            epoch,
            counter,
            host_s,
        }
    }

    #[test]
    fn offsets_are_learned_from_a_close_set_and_then_the_counters_decide() {
        let mut p = CounterPairing::new(30.0);
        // Too far apart to learn from (20 ms at 30 fps: the next frame
        // could be either).
        assert!(matches!(
            p.judge(&[c(1, 100, 10.0), c(1, 512, 10.020)]),
            Err(Unpaired::Spread { .. })
        ));
        // 3 ms apart: learned, offset 412.
        assert_eq!(p.judge(&[c(1, 101, 10.033), c(1, 513, 10.036)]), Ok(()));
        // Later: the same offset pairs, whatever the arrivals (a slow USB
        // transfer 25 ms late is still the same exposure).
        assert_eq!(p.judge(&[c(1, 130, 11.0), c(1, 542, 11.025)]), Ok(()));
        // A camera that delivered the next trigger's frame is refused,
        // however close its arrival.
        assert_eq!(
            p.judge(&[c(1, 131, 11.1), c(1, 544, 11.101)]),
            Err(Unpaired::Counter {
                index: 1,
                counter: 544,
                expected: 543
            })
        );
    }

    #[test]
    fn a_restarted_camera_forgets_the_offsets() {
        let mut p = CounterPairing::new(30.0);
        assert_eq!(p.judge(&[c(1, 100, 1.0), c(1, 500, 1.001)]), Ok(()));
        // cam1 restarted (epoch 2): its counter began again; the old
        // offset would refuse every set, a new one is learned.
        let s = [c(1, 200, 5.0), c(2, 3, 5.002)];
        assert!(!p.learned_for(&s));
        assert_eq!(p.judge(&s), Ok(()));
        assert_eq!(p.judge(&[c(1, 230, 6.0), c(2, 33, 6.04)]), Ok(()));
        assert!(p.judge(&[c(1, 231, 6.1), c(2, 33, 6.1)]).is_err());
    }

    #[test]
    fn counters_far_apart_or_wrapped_do_not_overflow() {
        let mut p = CounterPairing::new(90.0);
        assert_eq!(p.judge(&[c(0, u64::MAX, 1.0), c(0, 0, 1.001)]), Ok(()));
        assert_eq!(p.judge(&[c(0, u64::MAX, 2.0), c(0, 0, 2.0)]), Ok(()));
        assert!(p.judge(&[c(0, 0, 2.0), c(0, 0, 2.0)]).is_err());
        // A NaN arrival never learns.
        let mut q = CounterPairing::new(30.0);
        assert!(q.judge(&[c(0, 1, f64::NAN), c(0, 2, 1.0)]).is_err());
    }
}
