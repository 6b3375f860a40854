//! binpose-geom (work in progress).
