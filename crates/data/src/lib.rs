//! LeRobot datasets in and out. Arrives with issue 4.
