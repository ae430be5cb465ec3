//! Training and judging the airway's distance fields: the training loop (sampling,
//! Adam, schedules, threads: [`train`]), the sparse residual's fit
//! ([`residual_fit`]), and evaluation against the distance volume, the scan's wall
//! ([`eval`]) and shapes of exact distance ([`exact_eval`]).
//!
//! Split from `neural-field`, which keeps the models, their artifacts and their
//! queries (with the backward passes that belong to each model's math), so the
//! follower, which only loads and queries a verified field, links none of this: no
//! training loop, no optimiser, no evaluation (`cargo tree -p follower-site -e normal`
//! lists neither this crate nor follower-analysis).

pub mod eval;
pub mod exact_eval;
pub mod residual_fit;
pub mod train;
