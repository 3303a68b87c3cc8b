// marionette/config.hpp: feature macros, the index type and the overridable internal assert.
#pragma once
#include <cstdint>

#define MARIONETTE_VERSION_MAJOR 0
#define MARIONETTE_VERSION_MINOR 1
#define MARIONETTE_VERSION_PATCH 0
#define MARIONETTE_VERSION_STRING "0.1.0"

namespace marionette {
using index_t = std::int64_t;  // every size and index in shapes and kernels
}

// Internal invariants only (API boundaries use MARIONETTE_CHECK, which is always on).
// Users may define MARIONETTE_ASSERT before including marionette, as with eigen_assert.
#ifndef MARIONETTE_ASSERT
#ifdef NDEBUG
#define MARIONETTE_ASSERT(cond) ((void)0)
#else
#include <cassert>
#define MARIONETTE_ASSERT(cond) assert(cond)
#endif
#endif
