// The median of a tool's timings, as the tools report them in their JSON lines.
#pragma once

#include <algorithm>
#include <vector>

namespace forediff::cli {

// The middle value (the mean of the two middle values for an even count); 0 for no values, so a run that
// timed nothing reports 0 ms rather than reading out of bounds.
inline double median(std::vector<double> values) {
  if (values.empty()) return 0;
  const size_t n = values.size(), mid = n / 2;
  std::nth_element(values.begin(), values.begin() + static_cast<std::ptrdiff_t>(mid), values.end());
  const double upper = values[mid];
  if (n % 2) return upper;
  const double lower = *std::max_element(values.begin(), values.begin() + static_cast<std::ptrdiff_t>(mid));
  return 0.5 * (lower + upper);
}

}  // namespace forediff::cli
