//! Bridge to the Zumo 32U4 robots over TCP; not implemented yet.
