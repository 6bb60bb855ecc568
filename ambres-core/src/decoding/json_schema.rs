//! JSON Schema → regex (placeholder module; the compiler lands with the decoding engine).
