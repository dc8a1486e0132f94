//! vips client.
