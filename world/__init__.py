"""The simulated arena: pymunk physics, exact IR sensing and episode bookkeeping (no networking)."""
