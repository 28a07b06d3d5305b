//! What the agent's integration tests share.

pub mod plant_link;
