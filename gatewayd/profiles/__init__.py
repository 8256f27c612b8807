"""Application profiles and alarms (docs/profiles.md): alarms, leveling, rollover, solar tracker."""
