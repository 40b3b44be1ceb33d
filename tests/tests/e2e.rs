//! End-to-end tests, all in one binary so the workspace links a single test executable.

mod e2e {
    mod distributed;
    mod python_client;
    mod reference_behaviours;
    mod search;
}
