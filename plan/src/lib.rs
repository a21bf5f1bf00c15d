//! Decision-time planning (§3.2): the tree search with Q-backup and π-Q-backup over a trained
//! PTN's implicit transition model, the [`agent::Agent`] that acts with a test policy and
//! runs evaluation episodes, and the paper's planning tables (1: π–Q correlation, 2:
//! branching and backup).

pub mod agent;
mod helpers;
pub mod planner;
pub mod tables;
