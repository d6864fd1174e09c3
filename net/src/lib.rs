//! voxwarp's network layer: the 2.5D frame protocol, the render server and the client.
//!
//! Not built yet (issue 5). It depends on `reprojection` for the frame type and never on
//! `render-backend`: the server will be generic over a renderer trait.
