//! vips gRPC server.
