#pragma once
// (nothing from gloo/common/error.h is named by ProcessGroupGloo.hpp)
