//! bin-cloud (work in progress).
