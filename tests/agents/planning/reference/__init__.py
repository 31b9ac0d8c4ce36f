"""The classical planners as they were before the batched navigator and the planner's
lazy search (agents/planning at that time, imports aside): the reference the tests hold
the current code to, bit for bit."""
