//! The safe merging planner (paper Problem 2): the smallest merge time `T_m` on the `dt` grid
//! and its candidate `l` such that the energy-optimal cubic of eq. (6) through the boundary
//! conditions (7)–(8) satisfies the limits (2)–(3) over the whole horizon and the surrogate
//! headway constraint (13) `|mu_n^l - T_m| >= delta + C_n^l` holds for every HDV; with
//! one-sided margins, `T_m <= mu - delta - C-` (the CAV ahead of the HDV) or
//! `T_m >= mu + delta + C+` (behind it).
//!
//! Allocation-free: all scratch lives in fixed-size arrays on the stack.

use serde::Serialize;
use thiserror::Error;

use confmerge_env::{ScenarioConfig, MAX_CANDIDATES, MAX_HDVS};

use crate::bounds::Margin;
use crate::clearance::Clearance;
use crate::rounding::{ceil, floor};

/// Why the planner rejects a [`PlanRequest`] ([`check_request`] checks it before planning).
#[derive(Clone, Debug, Error, PartialEq)]
pub enum PlanError {
    /// The request lists no candidate positions.
    #[error("no merge candidates given")]
    NoCandidates,
    /// More HDVs than [`MAX_HDVS`] or more candidates than [`MAX_CANDIDATES`] (the sizes of the
    /// planner's stack buffers); holds the number of HDVs.
    #[error("too many HDVs ({0}; at most {MAX_HDVS}) or candidates (at most {MAX_CANDIDATES})")]
    TooLarge(usize),
    /// An arrival time `mu_n^l` is NaN.
    #[error("arrival time of HDV {hdv} at candidate {candidate} is NaN")]
    NanArrival {
        /// Row `n` of the entry: the HDV, front of the platoon first.
        hdv: usize,
        /// Column `l` of the entry: the candidate.
        candidate: usize,
    },
    /// A margin `C_n^l` is negative or NaN.
    #[error("margin of HDV {hdv} at candidate {candidate} is {value}; margins must be >= 0 (or +inf)")]
    BadMargin {
        /// Row `n` of the entry: the HDV, front of the platoon first.
        hdv: usize,
        /// Column `l` of the entry: the candidate.
        candidate: usize,
        /// The margin given, s.
        value: f64,
    },
    /// The CAV's position or speed is NaN or infinite.
    #[error("CAV state is not finite: p = {p}, v = {v}")]
    BadState {
        /// Position given, m.
        p: f64,
        /// Speed given, m/s.
        v: f64,
    },
    /// `arrivals` and `margins` differ in length, or their length is not a multiple of the
    /// number of candidates.
    #[error("arrays have {got} entries, expected {expected} (HDVs x candidates)")]
    Shape {
        /// Length of `margins`.
        expected: usize,
        /// Length of `arrivals`.
        got: usize,
    },
    /// A candidate index beyond the request's candidates.
    #[error("candidate {candidate} does not exist ({count} candidates)")]
    NoSuchCandidate {
        /// The index asked for.
        candidate: usize,
        /// How many candidates the request has.
        count: usize,
    },
}

/// Limits the planner works within (from the scenario).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PlannerLimits {
    /// Control step, s: merge times lie on this grid from `now`.
    pub dt: f64,
    /// Acceleration lower limit `u_min < 0` of eq. (2), m/s².
    pub u_min: f64,
    /// Acceleration upper limit `u_max > 0` of eq. (2), m/s².
    pub u_max: f64,
    /// Speed lower limit of eq. (3), m/s (kept over the whole plan).
    pub v_min: f64,
    /// Speed upper limit of eq. (3), m/s (kept over the whole plan).
    pub v_max: f64,
    /// Required time headway `delta` of constraint (13), s.
    pub delta: f64,
    /// Longest look-ahead, s.
    pub horizon: f64,
}

/// How far inside eq. (3) plans keep the speed, m/s. A plan is executed one constant
/// acceleration per step ([`Plan::tracking_accel`]), whose speeds differ from the cubic's by
/// `|a| dt²` on alternate steps (at most about 0.02 m/s for a merge 0.6 s or more ahead); a
/// plan that touched `v_max` would have the world clip those steps and leave the CAV short of
/// the candidate.
pub const TRACKING_SPEED_MARGIN: f64 = 0.05;

impl PlannerLimits {
    /// The scenario's limits, the speed limits tightened by [`TRACKING_SPEED_MARGIN`].
    pub fn from_config(cfg: &ScenarioConfig) -> Self {
        Self {
            dt: cfg.dt,
            u_min: cfg.cav_u_min,
            u_max: cfg.cav_u_max,
            v_min: cfg.cav_v_min + TRACKING_SPEED_MARGIN,
            v_max: cfg.cav_v_max - TRACKING_SPEED_MARGIN,
            delta: cfg.delta,
            horizon: cfg.time_limit,
        }
    }
}

/// A merge plan: `p(s) = p0 + v0 s + b s² + a s³` for `s` in `[0, T_m - now]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Plan {
    /// Index `l` of the candidate the plan merges at.
    pub candidate: usize,
    /// Position of the candidate, m (where the cubic ends).
    pub merge_position: f64,
    /// Absolute merge time, s.
    pub merge_time: f64,
    /// Merge speed `v_m`, m/s.
    pub merge_speed: f64,
    /// Cubic coefficients `[a, b, c, d]` of eq. (6) in local time `s = t - now`
    /// (`c = v0`, `d = p0`).
    pub coefficients: [f64; 4],
    /// Steps until the merge.
    pub steps: usize,
}

impl Plan {
    /// Acceleration at local time `s`, m/s².
    #[inline]
    pub fn accel(&self, s: f64) -> f64 {
        6.0 * self.coefficients[0] * s + 2.0 * self.coefficients[1]
    }

    /// Speed at local time `s`, m/s.
    #[inline]
    pub fn speed(&self, s: f64) -> f64 {
        let [a, b, c, _] = self.coefficients;
        3.0 * a * s * s + 2.0 * b * s + c
    }

    /// Position at local time `s`, m.
    #[inline]
    pub fn position(&self, s: f64) -> f64 {
        let [a, b, c, d] = self.coefficients;
        ((a * s + b) * s + c) * s + d
    }

    /// The command that executes step `k` of the plan (local time `k dt` to `(k+1) dt`) from
    /// the CAV's actual state `(p, v)`: the constant acceleration that lands on the cubic's
    /// position at the end of the step, exactly on the candidate in the merge step.
    ///
    /// The world integrates a constant acceleration per step (eq. (1)); applying the cubic's
    /// starting acceleration `u(k dt)` instead drops its `a dt³` term and leaves the CAV short
    /// of the candidate when it slows into the merge. Landing on the position keeps the plan's
    /// merge time and candidate; the speed it leaves differs from the cubic's by `a dt²`, which
    /// the next re-plan absorbs. Eq. (2) holds for free: the landing acceleration is the
    /// cubic's `u` at `(k + 1/3) dt`, between its values at the ends of the step.
    #[inline]
    pub fn tracking_accel(&self, k: usize, p: f64, v: f64, dt: f64) -> f64 {
        let end = if k + 1 >= self.steps {
            self.merge_position
        } else {
            self.position((k + 1) as f64 * dt)
        };
        2.0 * (end - p - v * dt) / (dt * dt)
    }
}

/// What the planner is given at one step.
#[derive(Clone, Copy, Debug)]
pub struct PlanRequest<'a> {
    /// Current absolute time, s (local time `s = 0` of the plan).
    pub now: f64,
    /// CAV position along the road, m.
    pub p: f64,
    /// CAV speed, m/s.
    pub v: f64,
    /// Candidate positions `l = 0..L`, m (candidates already reached are skipped).
    pub candidates: &'a [f64],
    /// Absolute arrival times `mu_n^l` (row `n` = HDV `n`, front first); observed arrivals for
    /// candidates an HDV has passed.
    pub arrivals: &'a [f64],
    /// Margins `C_n^l` on either side of each arrival (0 for observed arrivals; `+inf` on a
    /// side rules out the slots next to the HDV).
    pub margins: &'a [Margin],
}

/// The velocity profile of the cubic for `w = v_m - v0`: `(u(0), u(T), interior extremum)`.
#[inline]
fn profile(t: f64, slack: f64, v0: f64, w: f64) -> (f64, f64, Option<f64>) {
    // slack = D - v0 T; u(0) = (6 slack - 2 w T)/T², u(T) = (4 w T - 6 slack)/T².
    let t2 = t * t;
    let u0 = (6.0 * slack - 2.0 * w * t) / t2;
    let ut = (4.0 * w * t - 6.0 * slack) / t2;
    // u is linear in time, so v has an interior extremum iff u changes sign.
    let ext = if (u0 < 0.0 && ut > 0.0) || (u0 > 0.0 && ut < 0.0) {
        Some(v0 + u0 * u0 * t / (2.0 * (u0 - ut)))
    } else {
        None
    };
    (u0, ut, ext)
}

/// How far the speed profile for `w` leaves `[v_min, v_max]` (<= 0 when it does not); convex in
/// `w`. Used to check the closed form.
#[inline]
pub fn speed_violation(lim: &PlannerLimits, t: f64, slack: f64, v0: f64, w: f64) -> f64 {
    let (_, _, ext) = profile(t, slack, v0, w);
    let vm = v0 + w;
    let (lo, hi) = match ext {
        Some(e) => (vm.min(v0).min(e), vm.max(v0).max(e)),
        None => (vm.min(v0), vm.max(v0)),
    };
    (lim.v_min - lo).max(hi - lim.v_max)
}

/// The terminal speed change `w = v_m - v0` for reaching distance `dist` in time `t`: the
/// energy-optimal `u(T) = 0` (`w = 1.5 slack / T`) when feasible, else the feasible value closest
/// to it; `None` when no `v_m` satisfies (2)–(3) over the whole horizon.
///
/// Exact and O(1). With `x = w T` and `S = dist - v0 T`: `u(0) T² = 6S - 2x`, `u(T) T² = 4x - 6S`.
/// The acceleration limits and `v_m` in `[v_min, v_max]` bound `x` linearly. The speed has an
/// interior extremum only when `u` changes sign: a minimum `v0 - (x-3S)²/(3T(x-2S))` for
/// `x > max(3S, 1.5S)`, a maximum `v0 + (3S-x)²/(3T(2S-x))` for `x < min(3S, 1.5S)`; keeping
/// them within `[v_min, v_max]` is a quadratic inequality in `x` whose root caps that side of the
/// interval (the feasible set is convex, so it stays one interval).
pub fn choose_terminal_speed(lim: &PlannerLimits, t: f64, dist: f64, v0: f64) -> Option<f64> {
    let (lo, hi) = terminal_speed_range(lim, t, dist, v0)?;
    Some(energy_optimal_within(t, dist, v0, lo, hi))
}

/// The energy-optimal terminal speed change `w = 1.5 (dist - v0 t) / t` (`u(T) = 0`), clamped
/// into `[lo, hi]`.
#[inline]
fn energy_optimal_within(t: f64, dist: f64, v0: f64, lo: f64, hi: f64) -> f64 {
    (1.5 * (dist - v0 * t) / t).clamp(lo, hi.max(lo))
}

/// Every terminal speed change `w = v_m - v0` for which the cubic reaching `dist` in time `t`
/// keeps (2)–(3) over the whole horizon: the interval `[w_lo, w_hi]` ([`choose_terminal_speed`]
/// explains the closed form), `None` when it is empty.
pub fn terminal_speed_range(lim: &PlannerLimits, t: f64, dist: f64, v0: f64) -> Option<(f64, f64)> {
    let s = dist - v0 * t;
    let t2 = t * t;
    // Linear constraints on x = w T.
    let mut lo = ((6.0 * s - lim.u_max * t2) / 2.0)
        .max((6.0 * s + lim.u_min * t2) / 4.0)
        .max((lim.v_min - v0) * t);
    let mut hi = ((6.0 * s - lim.u_min * t2) / 2.0)
        .min((6.0 * s + lim.u_max * t2) / 4.0)
        .min((lim.v_max - v0) * t);
    // Where an interior extremum exists, keeping it within the limits is a quadratic
    // inequality; the allowed x are the union of three pieces, one interval since the feasible
    // set is convex.
    let c_min = (3.0 * s).max(1.5 * s); // above: interior minimum
    let c_max = (3.0 * s).min(1.5 * s); // below: interior maximum
    let a = 3.0 * t * (v0 - lim.v_min).max(0.0);
    let b = 3.0 * t * (lim.v_max - v0).max(0.0);
    let disc_min = a * (a + 4.0 * s);
    let disc_max = b * (b - 4.0 * s);
    let mut start = f64::INFINITY;
    let mut end = f64::NEG_INFINITY;
    let mut take = |from: f64, to: f64| {
        if from <= to {
            start = start.min(from);
            end = end.max(to);
        }
    };
    if disc_max >= 0.0 {
        let r = disc_max.sqrt();
        take(
            lo.max(0.5 * (6.0 * s - b - r)),
            hi.min(c_max).min(0.5 * (6.0 * s - b + r)),
        );
    }
    take(lo.max(c_max), hi.min(c_min));
    if disc_min >= 0.0 {
        let r = disc_min.sqrt();
        take(
            lo.max(c_min).max(0.5 * (6.0 * s + a - r)),
            hi.min(0.5 * (6.0 * s + a + r)),
        );
    }
    let tol = 1e-9 * t.max(1.0);
    if start > end + tol {
        return None;
    }
    lo = start;
    hi = end.max(start);
    debug_assert!(
        [lo, hi, (1.5 * s).clamp(lo, hi)]
            .iter()
            .all(|&x| speed_violation(lim, t, s, v0, x / t) <= 1e-6),
        "speed violated at an end of [{lo}, {hi}]"
    );
    Some((lo / t, hi / t))
}

/// Coefficients of the cubic through `p(0) = p0, v(0) = v0, p(T) = p0 + dist, v(T) = v0 + w`.
pub fn cubic(p0: f64, v0: f64, dist: f64, t: f64, w: f64) -> [f64; 4] {
    let slack = dist - v0 * t;
    let b = (3.0 * slack - w * t) / (t * t);
    let a = (w * t - 2.0 * slack) / (t * t * t);
    [a, b, v0, p0]
}

/// Time to cover `dist >= 0` from speed `v0 >= 0` at constant acceleration `accel > 0`: the
/// earliest a vehicle whose acceleration is at most `accel` can get there.
#[inline]
pub fn time_at_full_accel(dist: f64, v0: f64, accel: f64) -> f64 {
    // Written as 2 d / (v0 + sqrt(v0² + 2 a d)) (the root of d = v0 t + a t²/2 without the
    // cancellation of -v0 + sqrt(...) when a d is small against v0²).
    let dist = dist.max(0.0);
    2.0 * dist / (v0 + (v0 * v0 + 2.0 * accel * dist).sqrt()).max(f64::MIN_POSITIVE)
}

/// An HDV's arrival window `[arrival - early, arrival + late]` cut to what physics allows: no
/// arrival before `floor` (the earliest the HDV can reach the candidate, [`time_at_full_accel`]
/// with the scenario's `hdv_accel_limit`). Where the window reaches past `floor` it is cut there
/// (the true arrival lies in the cut window whenever it lay in the window, so coverage is kept);
/// a window wholly before `floor` is provably wrong and is moved to start at `floor`, its width
/// kept. Returns the arrival (clamped into the new window) and its margins.
pub fn floor_arrival(arrival: f64, margin: Margin, floor: f64) -> (f64, Margin) {
    let (lo, hi) = (arrival - margin.early, arrival + margin.late);
    // NaN anywhere: left as it is, for the planner's check to refuse (`PlanError`).
    if lo >= floor || floor.is_nan() || lo.is_nan() || hi.is_nan() || arrival.is_nan() {
        return (arrival, margin);
    }
    let new_lo = floor;
    let new_hi = if hi >= floor { hi } else { floor + (hi - lo) };
    let mu = arrival.clamp(new_lo, new_hi);
    (
        mu,
        Margin {
            early: mu - new_lo,
            late: new_hi - mu,
        },
    )
}

/// [`floor_arrival`] for an HDV `dist` m short of the candidate at speed `v0 >= 0`, its floor
/// `now` plus [`time_at_full_accel`] at `accel > 0`: the same result bit for bit, the floor
/// computed only where it can bind. The floor is at or before a window's start `lo` exactly
/// when the HDV at full acceleration covers `dist` within `tau = lo - now`:
/// `v0 tau + accel tau² / 2 >= dist`, which needs no square root and no division. Tested with a
/// margin far above rounding (`tau` shortened by `1e-9` s, `dist` lengthened by `1e-9` of itself
/// and `1e-9` m), a window that passes is returned as it is; the others go to the floor. Computing
/// the floor for every HDV and candidate each step had taken about a tenth of a `dense` sweep of
/// `conformal-rss`. The test is inlined into the caller's loop and the rest is a call: inlined
/// whole it was not, and the result coming back through memory stalled each step's loop over the
/// HDVs and candidates on the store (about a tenth of a planner's `act`, perf).
#[inline(always)]
pub fn floor_arrival_from(now: f64, arrival: f64, margin: Margin, dist: f64, v0: f64, accel: f64) -> (f64, Margin) {
    let tau = arrival - margin.early - now - 1e-9;
    // False for a NaN window or speed (a NaN `dist` counts as 0, as `time_at_full_accel` has it).
    if tau >= 0.0 && (v0 + 0.5 * accel * tau) * tau >= dist.max(0.0) * (1.0 + 1e-9) + 1e-9 {
        return (arrival, margin);
    }
    floor_arrival_at(now, arrival, margin, dist, v0, accel)
}

/// [`floor_arrival_from`] where its test did not pass the window as it is.
#[inline(never)]
fn floor_arrival_at(now: f64, arrival: f64, margin: Margin, dist: f64, v0: f64, accel: f64) -> (f64, Margin) {
    floor_arrival(arrival, margin, now + time_at_full_accel(dist, v0, accel))
}

/// Lower bound on the time to cover `dist` from `v0` under `u <= u_max`, `v <= v_max`.
fn earliest_arrival(lim: &PlannerLimits, dist: f64, v0: f64) -> f64 {
    let t_acc = ((lim.v_max - v0) / lim.u_max).max(0.0);
    let d_acc = v0 * t_acc + 0.5 * lim.u_max * t_acc * t_acc;
    if dist <= d_acc {
        time_at_full_accel(dist, v0, lim.u_max)
    } else {
        t_acc + (dist - d_acc) / lim.v_max
    }
}

/// Upper bound on the time to cover `dist` from `v0` under `u >= u_min`, `v >= v_min`.
fn latest_arrival(lim: &PlannerLimits, dist: f64, v0: f64) -> f64 {
    let t_dec = ((v0 - lim.v_min) / -lim.u_min).max(0.0);
    let d_dec = v0 * t_dec + 0.5 * lim.u_min * t_dec * t_dec;
    if dist <= d_dec {
        let disc = (v0 * v0 + 2.0 * lim.u_min * dist).max(0.0);
        (v0 - disc.sqrt()) / -lim.u_min
    } else {
        t_dec + (dist - d_dec) / lim.v_min
    }
}

/// How far below the bound [`latest_cubic_arrival`] divides by, m/s: room for rounding, so that
/// no merge time [`terminal_speed_range`] accepts lies beyond the bound.
const LATEST_MEAN_SPEED_SLACK: f64 = 1e-6;

/// Upper bound on the time of any cubic plan over `dist` from `v0 >= v_min`: no merge later
/// than this keeps `v >= v_min` (`terminal_speed_range` is `None` beyond it; property-tested).
/// From below `v_min` there is no such bound (the CAV may speed up to it at any pace): `+inf`.
///
/// A cubic's speed is a quadratic in `s` and stays `>= v_min` on `[0, T]`. Gauss-Radau
/// quadrature with nodes `0` and `2T/3` (weights 1/4 and 3/4) integrates quadratics exactly,
/// so its mean speed is `v0 / 4 + 3 v(2T/3) / 4 >= v_min + (v0 - v_min) / 4`, and `dist / T`
/// must reach that. The bang-bang bound (`latest_arrival`: brake to `v_min`, then cruise)
/// allows about twice as long at traffic speeds (`v0` = 25, `v_min` = 5 m/s; the two meet at
/// `v0 = v_min`), and the planner's search tried
/// every step in between: 99% of its calls of [`terminal_speed_range`] in `dense` were merge
/// times past this bound. (The planner's limits contain the current speed, so `v0 >= v_min`
/// there.)
pub fn latest_cubic_arrival(lim: &PlannerLimits, dist: f64, v0: f64) -> f64 {
    if v0 < lim.v_min {
        return f64::INFINITY;
    }
    let mean_speed_floor = lim.v_min + 0.25 * (v0 - lim.v_min) - LATEST_MEAN_SPEED_SLACK;
    if mean_speed_floor > 0.0 {
        dist / mean_speed_floor
    } else {
        f64::INFINITY
    }
}

/// Whether the world can execute a one-step merge: the constant acceleration that covers
/// `dist` in one step `dt` from speed `v` (what [`Plan::tracking_accel`] commands in the merge
/// step) satisfies eq. (2) and ends the step within eq. (3). The cubic through the same end
/// points may satisfy the limits while this step does not (its speed at the end differs by
/// `a dt²`); the world would then clip the command and the CAV would end the step short of the
/// candidate.
fn last_step_admissible(lim: &PlannerLimits, dist: f64, v: f64) -> bool {
    let dt = lim.dt;
    let u = 2.0 * (dist - v * dt) / (dt * dt);
    let v_end = v + u * dt;
    // The world's clipping moves the end position by at most `0.5 |excess| dt²`; this slack
    // keeps that below the crossing tolerance.
    let slack = confmerge_env::CROSSING_TOLERANCE / (dt * dt);
    u >= lim.u_min - slack
        && u <= lim.u_max + slack
        && v_end >= lim.v_min - slack * dt
        && v_end <= lim.v_max + slack * dt
}

/// Checks a request; errors name the offending entry.
pub fn check_request(req: &PlanRequest<'_>) -> Result<usize, PlanError> {
    let l_count = req.candidates.len();
    if l_count == 0 {
        return Err(PlanError::NoCandidates);
    }
    if !req.p.is_finite() || !req.v.is_finite() {
        return Err(PlanError::BadState { p: req.p, v: req.v });
    }
    if req.arrivals.len() != req.margins.len() || req.arrivals.len() % l_count != 0 {
        return Err(PlanError::Shape {
            expected: req.margins.len(),
            got: req.arrivals.len(),
        });
    }
    let n = req.arrivals.len() / l_count;
    if n > MAX_HDVS || l_count > MAX_CANDIDATES {
        return Err(PlanError::TooLarge(n));
    }
    for (i, (&mu, m)) in req.arrivals.iter().zip(req.margins).enumerate() {
        let (hdv, candidate) = (i / l_count, i % l_count);
        if mu.is_nan() {
            return Err(PlanError::NanArrival { hdv, candidate });
        }
        if let Some(c) = [m.early, m.late].into_iter().find(|c| c.is_nan() || *c < 0.0) {
            return Err(PlanError::BadMargin {
                hdv,
                candidate,
                value: c,
            });
        }
    }
    Ok(n)
}

/// Forbidden open windows `(lo, hi)` of merge times at candidate `l`, one per HDV.
fn windows(req: &PlanRequest<'_>, lim: &PlannerLimits, n: usize, l: usize, out: &mut [(f64, f64); MAX_HDVS]) {
    let l_count = req.candidates.len();
    // An HDV that was past the candidate before the episode began (arrival `-inf`) forbids
    // nothing; an HDV with an infinite margin is unbounded on that side.
    let mut early_unbounded = [false; MAX_HDVS];
    let mut late_unbounded = [false; MAX_HDVS];
    let mut any_unbounded = false;
    for i in 0..n {
        let (mu, c) = (req.arrivals[i * l_count + l], req.margins[i * l_count + l]);
        out[i] = if mu == f64::NEG_INFINITY {
            (f64::NEG_INFINITY, f64::NEG_INFINITY)
        } else {
            (mu - lim.delta - c.early, mu + lim.delta + c.late)
        };
        early_unbounded[i] = c.early.is_infinite() && mu.is_finite();
        late_unbounded[i] = c.late.is_infinite() && mu.is_finite();
        any_unbounded |= early_unbounded[i] || late_unbounded[i];
    }
    if !any_unbounded {
        return;
    }
    // No overtaking in one lane: an HDV arrives after its leader and before its follower. So an
    // HDV with no early bound arrives no earlier than the nearest HDV in front with one, and an
    // HDV with no late bound no later than the nearest one behind with one: its window starts at
    // that leader's window and ends at that follower's. Each side is its own bound: a finite
    // early margin keeps the slot in front of an HDV whose late margin is infinite (where a
    // calibration cell has too few scores for eps its bound is infinite, and the arrival floor
    // cuts the early side to the earliest arrival physics allows). A side taken from a
    // neighbour that would leave the window empty (the neighbour's bound put it on the wrong
    // side of this HDV's own, so one of them missed) is taken from the next neighbour out, which
    // bounds it too. An empty window of a passed HDV is not taken for a bound (it had forbidden
    // the gap in front of the first HDV behind it).
    for i in 0..n {
        if early_unbounded[i] {
            let end = out[i].1;
            out[i].0 = (0..i)
                .rev()
                .find(|&j| !early_unbounded[j] && out[j].0.is_finite() && out[j].0 <= end)
                .map_or(f64::NEG_INFINITY, |j| out[j].0);
        }
    }
    for i in (0..n).rev() {
        if late_unbounded[i] {
            let start = out[i].0;
            out[i].1 = (i + 1..n)
                .find(|&j| !late_unbounded[j] && out[j].1.is_finite() && out[j].1 >= start)
                .map_or(f64::INFINITY, |j| out[j].1);
        }
    }
}

/// Whether merging at candidate `l` at absolute time `t` keeps eq. (5) against every HDV's
/// bound: `t` lies outside every window `(mu - delta - C-, mu + delta + C+)` of Problem 2
/// (the windows [`plan`] searches between).
pub fn slot_is_free(req: &PlanRequest<'_>, lim: &PlannerLimits, l: usize, t: f64) -> Result<bool, PlanError> {
    let n = check_request(req)?;
    if l >= req.candidates.len() {
        return Err(PlanError::NoSuchCandidate {
            candidate: l,
            count: req.candidates.len(),
        });
    }
    let mut win = [(0.0, 0.0); MAX_HDVS];
    windows(req, lim, n, l, &mut win);
    Ok(!win[..n].iter().any(|&(lo, hi)| t > lo && t < hi))
}

/// Solves Problem 2 for one step. `Ok(None)` means no feasible plan exists.
pub fn plan(req: &PlanRequest<'_>, lim: &PlannerLimits) -> Result<Option<Plan>, PlanError> {
    plan_with_clearance(req, lim, None)
}

/// What a plan must keep on measured states ([`plan_with_clearance`]): the clearance at its
/// lane change (the RSS distance), and slots only between HDVs that are far enough apart now;
/// with each HDV's current speed and position (row `n` = HDV `n`, as in the request).
#[derive(Clone, Copy, Debug)]
pub struct ClearanceCheck<'a> {
    /// The distance plans keep at their lane change (`None`: eq. (5) alone).
    pub clearance: Option<Clearance>,
    /// HDV speeds now, m/s.
    pub speeds: &'a [f64],
    /// HDV positions now, m (where an HDV already through the candidate is placed from).
    pub positions: &'a [f64],
    /// The smallest measured headway, s, between consecutive HDVs (front to front, over the
    /// follower's speed) for the slot between them to be planned; `0` (or less) plans every
    /// slot. Eq. (5) puts the CAV `delta` behind its leader and `delta` ahead of its follower,
    /// so they must be `2 delta` apart when it merges; a gap that is narrower now opens only if
    /// the follower falls back or the leader pulls away, which the predictor, open loop,
    /// forecast for drivers who did neither (traced in `docs/safe-in-space.md`).
    pub min_slot_headway: f64,
    /// How far inside the clearance's merge speeds, m/s (finite, `>= 0`), the merge speed is kept
    /// where it can be: the energy-optimal speed clamped into `[v_lo + m, v_hi - m]` of
    /// [`ClearanceCheck::merge_speeds`] (a side no neighbour bounds keeps no margin; their
    /// midpoint where they are closer than `2 m`), then into what the acceleration and speed
    /// limits allow. Used only with a `clearance`; `0`: the energy-optimal speed among those
    /// that keep the clearance.
    pub merge_speed_margin: f64,
}

/// Forbids, in the windows `win` of one candidate, every time between the windows of HDVs `i`
/// and `i + 1` where `closed[i]` ([`ClearanceCheck::closed_slots`]): the leader's window becomes
/// the hull of the two (from the earlier start to the later end, so also where the predictions
/// put the follower's window before the leader's).
fn close_slots(win: &mut [(f64, f64)], closed: &[bool]) {
    for i in 1..win.len() {
        if closed[i - 1] {
            win[i - 1] = (win[i - 1].0.min(win[i].0), win[i - 1].1.max(win[i].1));
        }
    }
}

/// Lowest speed the clearance's time headways divide by, m/s (a stopped HDV then needs a long
/// but finite headway, not an infinite one).
const CLEARANCE_MIN_SPEED: f64 = 1.0;

impl ClearanceCheck<'_> {
    /// Which slots the measured headways close: entry `i` for the slot between HDVs `i` and
    /// `i + 1` (the first `n - 1` entries; `false` where every slot is planned).
    fn closed_slots(&self, n: usize) -> [bool; MAX_HDVS] {
        let mut closed = [false; MAX_HDVS];
        if self.min_slot_headway > 0.0 {
            for i in 1..n {
                let gap = self.positions[i - 1] - self.positions[i];
                closed[i - 1] = gap < self.min_slot_headway * self.speeds[i].max(CLEARANCE_MIN_SPEED);
            }
        }
        closed
    }

    /// The merge speeds `[v_lo, v_hi]` that keep, merging at candidate `l` at time `t`, the
    /// clearance to every bounded HDV (`None`: no speed does), each placed at `t` from its bound at the candidate at its current
    /// speed: an HDV through the candidate by `mu + C+` at `v` is at least `v (t - mu - C+)`
    /// past it at `t`, one not there before `mu - C-` at least `v (mu - C- - t)` short of it,
    /// both as long as it keeps its current speed (an approximation: speeds are measured, not
    /// bounded; the gate checks the measured states again at the lane change). An HDV already
    /// through the candidate (its arrival observed, at or before `now`) is placed from its
    /// measured position: `p + v (t - now)`.
    /// So the CAV needs `v (t - mu - C+) - length >= d(v_m, v)` behind it, which caps `v_m`
    /// ([`Clearance::max_rear_speed`]), and `v (mu - C- - t) - length >= d(v, v_m)` ahead of it,
    /// which floors `v_m` ([`Clearance::min_front_speed`]); `d` is [`Clearance::required_gap`].
    /// An HDV with one infinite margin is placed from its finite side where `t` lies beyond it;
    /// elsewhere it is left to the windows, which forbid its range (on the unbounded side up to
    /// its follower's window, or from its leader's).
    pub fn merge_speeds(&self, c: &Clearance, req: &PlanRequest<'_>, l: usize, t: f64) -> Option<(f64, f64)> {
        let l_count = req.candidates.len();
        let (mut v_lo, mut v_hi) = (0.0f64, f64::INFINITY);
        for (i, &v) in self.speeds.iter().enumerate() {
            let (mu, m) = (req.arrivals[i * l_count + l], req.margins[i * l_count + l]);
            if !mu.is_finite() {
                continue;
            }
            // Through the candidate (its arrival observed, and measured there; a predicted
            // arrival clamped at `now` is not enough): placed from its position, the CAV behind.
            let through = mu <= req.now && self.positions[i] + confmerge_env::CROSSING_TOLERANCE >= req.candidates[l];
            // Its distance past the candidate at `t` (at least), or short of it, and the speed
            // the distances are taken at.
            let (ahead, behind, v) = if through {
                (Some(self.positions[i] + v * (t - req.now) - req.candidates[l]), None, v)
            } else {
                let v = v.max(CLEARANCE_MIN_SPEED);
                let (latest, earliest) = (mu + m.late, mu - m.early);
                if t >= latest {
                    (Some(v * (t - latest)), None, v)
                } else if t <= earliest {
                    (None, Some(v * (earliest - t)), v)
                } else if m.early.is_infinite() || m.late.is_infinite() {
                    // Where an unbounded side leaves the HDV's place open, the windows keep the
                    // CAV away from it (they forbid its range, up to its follower's window or from
                    // its leader's).
                    continue;
                } else {
                    return None;
                }
            };
            if let Some(d) = ahead {
                v_hi = v_hi.min(c.max_rear_speed(d - c.length, v)?);
            }
            if let Some(d) = behind {
                v_lo = v_lo.max(c.min_front_speed(d - c.length, v)?);
            }
        }
        (v_lo <= v_hi).then_some((v_lo, v_hi))
    }
}

/// The merge speeds `margin` inside the clearance's `[v_lo, v_hi]` (its midpoint where it is
/// narrower than `2 margin`); `None` for no margin. A side the clearance does not bound (`v_lo`
/// 0, `v_hi` infinite: no neighbour limits it) keeps no margin.
fn robust_speeds(v_lo: f64, v_hi: f64, margin: f64) -> Option<(f64, f64)> {
    debug_assert!(margin.is_finite() && margin >= 0.0, "merge speed margin {margin}");
    if margin <= 0.0 {
        return None;
    }
    let a = if v_lo > 0.0 { v_lo + margin } else { f64::NEG_INFINITY };
    let b = if v_hi.is_finite() { v_hi - margin } else { f64::INFINITY };
    if a <= b {
        Some((a, b))
    } else {
        let mid = 0.5 * (v_lo + v_hi);
        Some((mid, mid))
    }
}

/// [`plan`] whose plans also keep `check`'s clearance at the lane change, where it has one
/// (`ClearanceCheck::merge_speeds` at the plan's merge time: eq. (5)'s time headway becomes,
/// for each HDV, the larger of `delta` and the RSS distance in time), and merge only into slots
/// whose HDVs are far enough apart now ([`ClearanceCheck::min_slot_headway`]).
pub fn plan_with_clearance(
    req: &PlanRequest<'_>,
    lim: &PlannerLimits,
    check: Option<&ClearanceCheck<'_>>,
) -> Result<Option<Plan>, PlanError> {
    let n = check_request(req)?;
    if let Some(c) = check {
        if let Some(len) = [c.speeds.len(), c.positions.len()].into_iter().find(|&len| len != n) {
            return Err(PlanError::Shape { expected: n, got: len });
        }
    }
    // The speed limits contain the current speed (which the margin of `from_config` may
    // exclude): a plan cannot undo where the CAV already is.
    let lim = &PlannerLimits {
        v_min: lim.v_min.min(req.v),
        v_max: lim.v_max.max(req.v),
        ..*lim
    };
    let dt = lim.dt;
    let max_steps = floor(lim.horizon / dt) as usize;
    let mut best: Option<Plan> = None;
    let mut win = [(0.0, 0.0); MAX_HDVS];
    let closed = check.map_or([false; MAX_HDVS], |c| c.closed_slots(n));
    for (l, &c) in req.candidates.iter().enumerate() {
        let dist = c - req.p;
        // A candidate within the crossing tolerance counts as reached (the world's rule).
        if confmerge_env::reaches(req.p, c) {
            continue;
        }
        let k_lo = ceil((earliest_arrival(lim, dist, req.v) / dt) - 1e-9).max(1.0) as usize;
        let latest = latest_arrival(lim, dist, req.v).min(latest_cubic_arrival(lim, dist, req.v));
        let k_hi = (floor((latest / dt) + 1e-9) as usize).min(max_steps);
        let k_hi = match &best {
            Some(b) => k_hi.min(b.steps.saturating_sub(1)), // only strictly earlier plans help
            None => k_hi,
        };
        if k_lo > k_hi {
            continue;
        }
        windows(req, lim, n, l, &mut win);
        close_slots(&mut win[..n], &closed[..n.saturating_sub(1)]);
        // The windows by start, walked with the times: `reach` is the latest end of those started
        // before `t_abs`, so `t_abs` is inside a window exactly when `reach > t_abs` (and inside
        // the one ending at `reach`). Jumping to that end skips only forbidden times, so the
        // times tried are those of a scan of every window at every time, in the same order. A
        // NaN start (an arrival and an early margin both `+inf`) contains no time, so it sorts
        // last and never starts.
        let start = |lo: f64| if lo.is_nan() { f64::INFINITY } else { lo };
        win[..n].sort_unstable_by(|a, b| start(a.0).total_cmp(&start(b.0)));
        let (mut started, mut reach) = (0, f64::NEG_INFINITY);
        let mut k = k_lo;
        while k <= k_hi {
            let t_abs = req.now + k as f64 * dt;
            while started < n && win[started].0 < t_abs {
                reach = reach.max(win[started].1);
                started += 1;
            }
            // Inside a forbidden window? Jump to its end.
            if reach > t_abs {
                if reach.is_infinite() {
                    break;
                }
                let next = ceil((reach - req.now) / dt - 1e-9) as usize;
                k = next.max(k + 1);
                continue;
            }
            let t = k as f64 * dt;
            if k == 1 && !last_step_admissible(lim, dist, req.v) {
                k += 1;
                continue;
            }
            if let Some((mut w_lo, mut w_hi)) = terminal_speed_range(lim, t, dist, req.v) {
                let mut robust = None;
                // With a clearance to keep, the merge speed is the energy-optimal one among those
                // that keep it (it is the energy-optimal one when that keeps it).
                if let Some((check, c)) = check.and_then(|ch| ch.clearance.as_ref().map(|c| (ch, c))) {
                    let Some((v_lo, v_hi)) = check.merge_speeds(c, req, l, t_abs) else {
                        k += 1;
                        continue;
                    };
                    (w_lo, w_hi) = (w_lo.max(v_lo - req.v), w_hi.min(v_hi - req.v));
                    if w_lo > w_hi {
                        k += 1;
                        continue;
                    }
                    robust = robust_speeds(v_lo, v_hi, check.merge_speed_margin);
                }
                let w = match robust {
                    Some((a, b)) => energy_optimal_within(t, dist, req.v, a - req.v, b - req.v).clamp(w_lo, w_hi),
                    None => energy_optimal_within(t, dist, req.v, w_lo, w_hi),
                };
                best = Some(Plan {
                    candidate: l,
                    merge_position: c,
                    merge_time: t_abs,
                    merge_speed: req.v + w,
                    coefficients: cubic(req.p, req.v, dist, t, w),
                    steps: k,
                });
                break;
            }
            k += 1;
        }
    }
    Ok(best)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> PlannerLimits {
        PlannerLimits::from_config(&ScenarioConfig::default())
    }

    /// The CAV at the ramp's start at 20 m/s, no HDVs.
    fn empty_road(candidates: &[f64]) -> PlanRequest<'_> {
        PlanRequest {
            now: 0.0,
            p: 0.0,
            v: 20.0,
            candidates,
            arrivals: &[],
            margins: &[],
        }
    }

    /// A leader predicted at the candidate (200 m) in 4 s and a follower in 6.2 s, both at 25 m/s,
    /// the follower at 45 m now, 45 m behind the CAV at 90 m at 22 m/s (only the predictions
    /// place them at the candidate; the positions count once through it). The plan with `margins`
    /// (leader, follower) and the merge speed margin `merge_speed_margin`, and the speeds that
    /// keep the clearance at its merge time.
    fn plan_beside_a_follower(margins: [Margin; 2], merge_speed_margin: f64) -> (Plan, Option<(f64, f64)>) {
        let lim = limits();
        let cands = [200.0];
        let arrivals = [4.0, 6.2];
        let req = PlanRequest {
            p: 90.0,
            v: 22.0,
            arrivals: &arrivals,
            margins: &margins,
            ..empty_road(&cands)
        };
        let (speeds, positions) = ([25.0, 25.0], [150.0, 45.0]);
        let clearance = Clearance::from_config(&ScenarioConfig::default(), 0.5);
        let check = ClearanceCheck {
            clearance: Some(clearance),
            speeds: &speeds,
            positions: &positions,
            min_slot_headway: 0.0,
            merge_speed_margin,
        };
        let plan = plan_with_clearance(&req, &lim, Some(&check)).unwrap().unwrap();
        let speeds = check.merge_speeds(&clearance, &req, 0, plan.merge_time);
        (plan, speeds)
    }

    /// A follower whose clearance floors the merge speed: the plan without a margin merges on
    /// that floor, with a margin of 1 m/s exactly 1 m/s above it, at the same time. The leader
    /// holds the merge to 5 s from now (its window ends at `mu + delta`); the follower is then
    /// 30 m short of the candidate, where a CAV at 22 m/s (the energy-optimal speed: 110 m in
    /// 5 s) needs about 23.3 m/s.
    #[test]
    fn a_merge_speed_margin_lifts_a_speed_on_the_follower_s_floor() {
        let (plain, speeds) = plan_beside_a_follower([Margin::symmetric(0.0); 2], 0.0);
        let (robust, _) = plan_beside_a_follower([Margin::symmetric(0.0); 2], 1.0);
        assert_eq!((plain.candidate, plain.steps), (0, 50));
        assert_eq!((robust.candidate, robust.steps), (0, 50));
        let (v_lo, v_hi) = speeds.unwrap();
        assert!((v_lo - 23.26).abs() < 0.01 && v_hi > v_lo + 2.0, "[{v_lo}, {v_hi}]");
        assert!((plain.merge_speed - v_lo).abs() < 1e-9, "{plain:?}");
        assert!((robust.merge_speed - (v_lo + 1.0)).abs() < 1e-9, "{robust:?}");
    }

    /// Each side of a margin is its own bound: the follower above with no late bound (a bound's
    /// cell with too few calibration scores, cut by the arrival floor) arrives no earlier than
    /// its finite early side says, so the CAV still merges in front of it, at the same time, on
    /// the floor its clearance sets from that side. (Taken as unbounded on both sides, it had
    /// closed every slot after its leader's window: no plan.) With no early bound instead it may
    /// be anywhere behind its leader, and the CAV merges behind it.
    #[test]
    fn an_infinite_side_leaves_the_other_side_s_slot() {
        let bounded = Margin::symmetric(0.0);
        let (plain, plain_speeds) = plan_beside_a_follower([bounded; 2], 0.0);
        let open_late = Margin {
            early: 0.0,
            late: f64::INFINITY,
        };
        let (plan, speeds) = plan_beside_a_follower([bounded, open_late], 0.0);
        assert_eq!((plan.candidate, plan.steps), (plain.candidate, plain.steps));
        assert_eq!(plan.merge_speed, plain.merge_speed);
        assert_eq!(speeds.unwrap().0, plain_speeds.unwrap().0);
        assert!((plain_speeds.unwrap().0 - 23.26).abs() < 0.01, "{plain_speeds:?}");
        let open_early = Margin {
            early: f64::INFINITY,
            late: 0.0,
        };
        let (behind, _) = plan_beside_a_follower([bounded, open_early], 0.0);
        assert!(behind.merge_time >= 6.2 + limits().delta - 1e-9, "{behind:?}");
    }

    #[test]
    fn empty_road_merges_at_earliest_feasible_time() {
        let lim = limits();
        let cands = [200.0, 220.0];
        let req = PlanRequest {
            now: 0.0,
            p: 0.0,
            v: 20.0,
            candidates: &cands,
            arrivals: &[],
            margins: &[],
        };
        let plan = plan(&req, &lim).unwrap().unwrap();
        assert_eq!(plan.candidate, 0);
        assert!((plan.position(plan.steps as f64 * lim.dt) - 200.0).abs() < 1e-9);
        // Earliest: no cubic reaches the candidate one step sooner, and none can beat the
        // bang-bang lower bound (full acceleration to v_max).
        let t = plan.steps as f64 * lim.dt;
        assert!(
            choose_terminal_speed(&lim, t - lim.dt, 200.0, 20.0).is_none(),
            "one step earlier is feasible"
        );
        assert!(t >= earliest_arrival(&lim, 200.0, 20.0));
        assert_eq!(plan.merge_time, t);
    }

    /// One-sided margins: the window an HDV forbids is `(mu - delta - early, mu + delta + late)`.
    /// With the HDV predicted right at the empty-road merge time, a large `late` pushes the merge
    /// to `mu + delta + late` and a large `early` changes nothing then (the CAV is behind it), and
    /// swapping them moves the merge by exactly the difference.
    #[test]
    fn each_side_of_a_one_sided_window_bounds_its_own_slot() {
        let lim = limits();
        let cands = [200.0];
        let empty = empty_road(&cands);
        let earliest = plan(&empty, &lim).unwrap().unwrap().merge_time;
        let merge_behind = |m: Margin| {
            let req = PlanRequest {
                arrivals: &[earliest],
                margins: &[m],
                ..empty
            };
            plan(&req, &lim).unwrap().unwrap().merge_time
        };
        let late_wide = merge_behind(Margin { early: 0.0, late: 2.0 });
        assert!(
            (late_wide - (earliest + lim.delta + 2.0)).abs() <= lim.dt + 1e-9,
            "{late_wide}"
        );
        let early_wide = merge_behind(Margin { early: 2.0, late: 0.0 });
        assert!(
            (early_wide - (earliest + lim.delta)).abs() <= lim.dt + 1e-9,
            "{early_wide}"
        );
        assert!((late_wide - early_wide - 2.0).abs() <= lim.dt + 1e-9);
        // An infinite side makes the HDV unbounded: no slot next to it at all (here: none).
        assert!(plan(
            &PlanRequest {
                arrivals: &[earliest],
                margins: &[Margin {
                    early: 0.0,
                    late: f64::INFINITY
                }],
                ..empty
            },
            &lim
        )
        .unwrap()
        .is_none());
    }

    /// One-sided infinite margins in a row, checked time by time (`slot_is_free`): with `d =
    /// delta`, A at 4 s and D at 14 s are bounded (margin 0); B at 8 s and C at 11 s have an
    /// early margin of 1 s and no late bound, so each forbids from its own start to D's end and
    /// the slot between A and B stays open; E at 21 s (early margin 0, no late bound) is followed
    /// by F, bounded at 15 s, whose window ends before E's starts (one of the two bounds missed):
    /// E's window ends at the next follower's, G's at 30 s, not at F's (which would leave it empty).
    #[test]
    fn a_row_of_open_late_sides_takes_each_end_from_a_follower_behind() {
        let lim = limits();
        let d = lim.delta;
        let cands = [200.0];
        let arrivals = [4.0, 8.0, 11.0, 14.0, 21.0, 15.0, 30.0];
        let open = |early| Margin {
            early,
            late: f64::INFINITY,
        };
        let zero = Margin::symmetric(0.0);
        let margins = [zero, open(1.0), open(1.0), zero, open(0.0), zero, zero];
        let req = PlanRequest {
            arrivals: &arrivals,
            margins: &margins,
            ..empty_road(&cands)
        };
        let free = |t: f64| slot_is_free(&req, &lim, 0, t).unwrap();
        assert!(free(4.0 + d + 0.01) && free(7.0 - d - 0.01), "the slot between A and B");
        assert!(!free(7.0 - d + 0.01) && !free(14.0 + d - 0.01), "B and C up to D's end");
        assert!(free(16.0 + d + 0.01) && free(21.0 - d - 0.01), "before E");
        assert!(
            !free(21.0 - d + 0.01) && !free(25.0) && !free(30.0 + d - 0.01),
            "E up to G's end"
        );
        assert!(free(30.0 + d + 0.01), "behind G");
    }

    #[test]
    fn an_hdv_past_the_candidate_before_the_episode_forbids_nothing() {
        // HDV 0 passed candidate 0 before the episode (arrival -inf); HDV 1 arrives at 20 s. The
        // gap in front of HDV 1 is open: the earliest merge is the empty-road one.
        let lim = limits();
        let cands = [200.0];
        let empty = empty_road(&cands);
        let earliest = plan(&empty, &lim).unwrap().unwrap().merge_time;
        let req = PlanRequest {
            arrivals: &[f64::NEG_INFINITY, 20.0],
            margins: &[Margin::symmetric(0.0), Margin::symmetric(0.5)],
            ..empty
        };
        assert_eq!(plan(&req, &lim).unwrap().unwrap().merge_time, earliest);
        // (The unbounded rule itself: planner_props.rs, unbounded_hdv_rules_out_the_slots_next_to_it.)
    }

    #[test]
    fn typed_errors() {
        let lim = limits();
        let cands = [200.0];
        let base = PlanRequest {
            now: 0.0,
            p: 0.0,
            v: 20.0,
            candidates: &cands,
            arrivals: &[5.0],
            margins: &[Margin::symmetric(0.5)],
        };
        assert!(matches!(
            plan(
                &PlanRequest {
                    candidates: &[],
                    ..base
                },
                &lim
            ),
            Err(PlanError::NoCandidates)
        ));
        assert!(matches!(
            plan(
                &PlanRequest {
                    arrivals: &[f64::NAN],
                    ..base
                },
                &lim
            ),
            Err(PlanError::NanArrival { .. })
        ));
        assert!(matches!(
            plan(
                &PlanRequest {
                    margins: &[Margin::symmetric(-1.0)],
                    ..base
                },
                &lim
            ),
            Err(PlanError::BadMargin { .. })
        ));
        assert!(matches!(
            plan(&PlanRequest { v: f64::NAN, ..base }, &lim),
            Err(PlanError::BadState { .. })
        ));
        assert!(plan(
            &PlanRequest {
                margins: &[Margin::symmetric(f64::INFINITY)],
                ..base
            },
            &lim
        )
        .unwrap()
        .is_none());
    }
}
