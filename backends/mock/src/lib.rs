//! ambres backend crate (in progress).
