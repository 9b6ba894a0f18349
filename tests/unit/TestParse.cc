// SPDX-License-Identifier: Apache-2.0
// Strict parsing of option values: whole strings, finite numbers, exact counts.
#include <tsvdb/Exception.h>
#include <tsvdb/util/Parse.h>

#include <gtest/gtest.h>

using namespace tsvdb;

TEST(TestParse, NumbersAreWholeAndFinite)
{
    EXPECT_EQ(util::parseNumber("2.5", "x"), 2.5);
    EXPECT_EQ(util::parseNumber("-1e-3 ", "x"), -1e-3);
    for (const char* bad : {"", " ", "abc", "1.5x", "nan", "inf", "-inf", "1e999", "0x", "1,2"})
        EXPECT_THROW(util::parseNumber(bad, "x"), ValueError) << bad;
    EXPECT_EQ(util::parseNumbers("1,2,3", "x"), (std::vector<double>{1, 2, 3}));
    for (const char* bad : {"", ",", "1,", ",1", "1,,2", "1,nan"})
        EXPECT_THROW(util::parseNumbers(bad, "x"), ValueError) << bad;
    try {
        util::parseNumbers("1,b", "--flag");
        FAIL();
    } catch (const ValueError& e) {
        EXPECT_NE(std::string(e.what()).find("--flag"), std::string::npos);
    }
}

TEST(TestParse, TriplesTakeOneOrExactlyThreeNumbers)
{
    EXPECT_EQ(util::parseTriple("0.5", "x"), (std::array<double, 3>{0.5, 0.5, 0.5}));
    EXPECT_EQ(util::parseTriple("1,2,3", "x"), (std::array<double, 3>{1, 2, 3}));
    for (const char* bad : {"1,2", "1,2,3,4", "", "1,2,", "a,b,c"})
        EXPECT_THROW(util::parseTriple(bad, "x"), ValueError) << bad;
}

TEST(TestParse, ColoursAreNonNegativeTriples)
{
    const auto c = util::parseColours("1,0,0;0,0.5,1", "--palette");
    ASSERT_EQ(c.size(), 2u);
    EXPECT_EQ(c[1], (std::array<double, 3>{0, 0.5, 1}));
    for (const char* bad : {"", ";", "1,0,0;", "1,0", "1,0,0;0,0", "-1,0,0", "1,0,0;;0,0,1", "1,0,nan"})
        EXPECT_THROW(util::parseColours(bad, "--palette"), ValueError) << bad;
}
