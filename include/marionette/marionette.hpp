// marionette/marionette.hpp: the umbrella include.
#pragma once
#include "config.hpp"
#include "core/error.hpp"
#include "core/parallel.hpp"
#include "core/rng.hpp"
#include "core/shape.hpp"
#include "core/tensor.hpp"
#include "autograd/var.hpp"
#include "autograd/tape.hpp"
#include "autograd/gradcheck.hpp"
#include "ops/elementwise.hpp"
#include "ops/unary.hpp"
#include "ops/reduce.hpp"
