//! rcp-geom
