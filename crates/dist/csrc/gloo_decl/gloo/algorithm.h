#pragma once
// (nothing from gloo/algorithm.h is named by ProcessGroupGloo.hpp)
