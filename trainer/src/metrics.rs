//! Named loss terms. A stage's loss reports each of its terms as a (name, sum, count) entry; the
//! loop adds the entries of its micro-batches, all-reduces them over the ranks as one vector and
//! logs sum / count under each name. The names are the metrics keys on disk (`metrics.jsonl`,
//! and TensorBoard as [`tag`]), so nothing outside a stage knows which terms the stage has.

use std::collections::BTreeMap;

/// One named term of a loss: its sum, and what the logged value divides it by.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Term {
    pub name: &'static str,
    pub sum: f64,
    pub count: f64,
    /// A part of the total that is already normalised over the global batch (its sum is the
    /// value); needed for the total, not logged on its own.
    pub share: bool,
}

/// The terms of one micro-batch, of one rank's step, or of the whole step: the same names in the
/// same order each time, so they add position by position.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LossSums {
    terms: Vec<Term>,
}

impl LossSums {
    pub fn new() -> Self {
        LossSums::default()
    }

    /// A term logged as `sum / count` (0 when nothing was counted).
    pub fn mean(mut self, name: &'static str, sum: f64, count: f64) -> Self {
        self.terms.push(Term { name, sum, count, share: false });
        self
    }

    /// A term that enters the total as its sum, unlogged (see [`Term::share`]).
    pub fn share(mut self, name: &'static str, sum: f64) -> Self {
        self.terms.push(Term { name, sum, count: 0.0, share: true });
        self
    }

    /// Add another micro-batch's (or rank's) terms. The first addition into an empty value
    /// takes the other's names.
    pub fn add(&mut self, other: &LossSums) {
        if self.terms.is_empty() {
            self.terms = other.terms.iter().map(|t| Term { sum: 0.0, count: 0.0, ..*t }).collect();
        }
        debug_assert!(self.terms.iter().map(|t| t.name).eq(other.terms.iter().map(|t| t.name)));
        for (t, o) in self.terms.iter_mut().zip(&other.terms) {
            t.sum += o.sum;
            t.count += o.count;
        }
    }

    /// `[sum, count]` of every term, in order (the vector the ranks exchange).
    pub fn to_vec(&self) -> Vec<f64> {
        self.terms.iter().flat_map(|t| [t.sum, t.count]).collect()
    }

    /// The same names with the values of [`LossSums::to_vec`]'s layout.
    pub fn with_values(&self, values: &[f64]) -> LossSums {
        let terms = self
            .terms
            .iter()
            .zip(values.chunks(2))
            .map(|(t, v)| Term { sum: v[0], count: v.get(1).copied().unwrap_or(0.0), ..*t })
            .collect();
        LossSums { terms }
    }

    /// The logged value of term `name`: sum / count, 0 when nothing was counted or there is no
    /// such term.
    pub fn mean_of(&self, name: &str) -> f64 {
        self.find(name).map_or(0.0, |t| if t.count > 0.0 { t.sum / t.count } else { 0.0 })
    }

    /// The sum of term `name` (0 when there is none).
    pub fn sum_of(&self, name: &str) -> f64 {
        self.find(name).map_or(0.0, |t| t.sum)
    }

    /// (name, logged value) of every logged term, in order.
    pub fn logged(&self) -> Vec<(&'static str, f64)> {
        self.terms.iter().filter(|t| !t.share).map(|t| (t.name, self.mean_of(t.name))).collect()
    }

    fn find(&self, name: &str) -> Option<&Term> {
        self.terms.iter().find(|t| t.name == name)
    }
}

/// The loss of a step as it is logged and stored with checkpoints: `loss` (the total) and every
/// term of the stage, by name.
pub fn loss_values(total: f64, terms: &[(&'static str, f64)]) -> BTreeMap<String, f64> {
    std::iter::once(("loss".to_string(), total)).chain(terms.iter().map(|&(k, v)| (k.to_string(), v))).collect()
}

/// The TensorBoard tag of a metrics key: `loss/<key>`, less a trailing `_loss` (`action_loss` →
/// `loss/action`), as the tags have always been written.
pub fn tag(key: &str) -> String {
    format!("loss/{}", key.strip_suffix("_loss").unwrap_or(key))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn terms_add_by_position_exchange_as_pairs_and_log_their_means() {
        let micro = |x: f64| LossSums::new().mean("ce", 2.0 * x, 4.0).share("gan", x).mean("empty", x, 0.0);
        let mut step = LossSums::new();
        step.add(&micro(1.0));
        step.add(&micro(0.5));
        assert_eq!(step.to_vec(), vec![3.0, 8.0, 1.5, 0.0, 1.5, 0.0]);
        assert_eq!(step.logged(), vec![("ce", 3.0 / 8.0), ("empty", 0.0)]);
        assert_eq!((step.sum_of("gan"), step.mean_of("missing")), (1.5, 0.0));
        let doubled: Vec<f64> = step.to_vec().iter().map(|v| 2.0 * v).collect();
        let reduced = step.with_values(&doubled);
        assert_eq!((reduced.mean_of("ce"), reduced.sum_of("gan")), (3.0 / 8.0, 3.0));
    }

    #[test]
    fn tags_keep_the_names_tensorboard_runs_already_have() {
        assert_eq!(tag("ce_language"), "loss/ce_language");
        assert_eq!(tag("action_loss"), "loss/action");
        assert_eq!(tag("gan_g_loss"), "loss/gan_g");
        assert_eq!(
            loss_values(1.5, &[("ce", 1.0)]).into_iter().collect::<Vec<_>>(),
            [("ce".to_string(), 1.0), ("loss".to_string(), 1.5)]
        );
    }
}
