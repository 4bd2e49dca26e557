"""One router per resource: maps, plan, missions, robot, health."""
