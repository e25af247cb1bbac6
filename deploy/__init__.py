"""Data a swarm is deployed with: scenarios, studies, fault schedules, zenoh configs."""
